"""hosm_ros: higher-order sliding mode control of an electropneumatic actuator on ROS 2."""
