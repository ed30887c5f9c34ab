"""Swarm model and simulator core (no rclpy)."""
