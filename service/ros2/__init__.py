"""ROS 2 interoperability without ROS: rmw_zenoh's wire conventions (and, next, the messages)."""
