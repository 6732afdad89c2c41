"""The ROS 2 bridge: the run's streams as standard ROS 2 messages, and a ROS 2 node's wrench as
the run's thrust command (docs/ros2.md). Needs the ``ros2`` extra (rclpy and the message
packages); nothing else in the project imports it."""
