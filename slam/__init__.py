"""The collaborative SLAM worker (issue 5)."""
