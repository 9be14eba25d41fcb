"""ROS 2 nodes: thin shells converting messages and parameters to core calls."""
