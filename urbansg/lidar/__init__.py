"""LiDAR geometry shared by the agent (odometry) and the SLAM worker (loop verification)."""
