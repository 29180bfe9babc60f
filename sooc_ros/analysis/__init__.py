"""Offline analysis of recorded bags (no rclpy needed)."""
