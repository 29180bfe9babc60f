"""Studies: each one a configuration, its runs on the ROS-free services and its figure through
analysis/ (`sooc replan`'s comparison and delay study). The services keep only what the nodes and
the CLI call."""
