"""mcap bags in the layout rosbag2 writes (profile ros2, ros2msg schemas, cdr messages)."""
