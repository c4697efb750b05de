"""The wire: Zenoh sessions, message schemas, ROS 2 CDR, the pose client and `any6d subscribe`."""
