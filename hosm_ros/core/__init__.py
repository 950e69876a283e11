"""ROS-free core of hosm_ros: plant model, gains, control law, trajectory, metrics.

Nothing in this package imports rclpy or message types; everything exchanges
floats, numpy arrays and frozen dataclasses in SI units.
"""
