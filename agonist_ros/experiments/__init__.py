"""Offline protocols, analysis and plots of the paper's experiments; no rclpy."""
