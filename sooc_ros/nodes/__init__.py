"""Thin rclpy adapters: parameters, subscriptions, conversions, threading. No maths here."""
