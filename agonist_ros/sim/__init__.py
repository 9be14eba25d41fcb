"""Musculoskeletal simulator of the paper's model; no rclpy."""
