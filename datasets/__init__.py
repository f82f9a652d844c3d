"""Frame sources behind one interface: the simulator, KITTI odometry, Oxford Radar RobotCar.

Open any of them with ``datasets.spec.open_dataset(spec)``.
"""
