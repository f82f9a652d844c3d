"""A simulated multi-agent city (OSM or procedural) with LiDAR, camera masks and an open-vocabulary detector."""
