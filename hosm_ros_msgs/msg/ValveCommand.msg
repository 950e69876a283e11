# The two servovalve voltages, published by the controller on /actuator/command
# in answer to one ActuatorState sample.

std_msgs/Header header   # stamp: copied from the state sample this command answers
uint64 sample            # the ActuatorState.sample this command answers
float64 u_p              # V, chamber-P valve input, in [-10, 10]; > 0 fills chamber P
float64 u_n              # V, chamber-N valve input, in [-10, 10]; > 0 fills chamber N
