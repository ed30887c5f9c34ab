"""Recovery policies behind one interface, and their evaluation (no rclpy)."""
