# One sample of the reference trajectory, stamped with the instant it is for
# (published ahead of time on /reference; the controller picks the sample whose
# stamp matches each state sample).

std_msgs/Header header   # stamp: the instant this reference is for
uint64 sample            # reference sample index, +1 each period
float64 position         # m, desired position x4_ref
float64 velocity         # m/s, first derivative of position
float64 acceleration     # m/s^2, second derivative of position
float64 jerk             # m/s^3, third derivative of position
float64 pressure_p       # Pa, absolute, desired chamber-P pressure x1_ref (MIMO)
float64 pressure_p_rate  # Pa/s, derivative of pressure_p
