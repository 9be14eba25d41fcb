"""Command-line tools of agonist_ros that need no ROS graph."""
