"""Device protocols (CAN regulators, glove stream, tracker); no rclpy."""
