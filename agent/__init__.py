"""The agent pipeline that runs on each vehicle: preprocessing, LiDAR odometry, keyframes,
open-vocabulary perception projected onto LiDAR, 2-D tracking, and streaming to the server.

Algorithms (preprocess, odometry, keyframes, detectors, projection, tracking, pipeline) never
import gRPC; only ``agent.streaming`` talks to the server, through ingest.client and ingest.transforms_client.
"""
