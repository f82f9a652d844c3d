"""Frame sources behind one interface: the simulator, KITTI odometry, Oxford Radar RobotCar.

Open any of them with ``urbansg.sources.spec.open_dataset(spec)``.
"""
