"""Pure control core: no rclpy import anywhere in this package."""
