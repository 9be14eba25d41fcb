"""Test-session setup: an isolated ROS graph per run (own ROS_DOMAIN_ID, localhost only)."""

import os

# Set before anything initialises rclpy, so no run ever sees another run's nodes.
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
