# One sample of the actuator's sensors, as the plant simulator or a hardware
# driver publishes it on /actuator/state once per sampling period.
# Sign convention (REP-103 style, SI units): see the paper's eq (1).

std_msgs/Header header   # stamp: the instant the sensors were sampled
uint64 sample            # sample counter: +1 each period, never repeats
float64 position         # m, 0 at mid-stroke, positive as chamber P grows
float64 velocity         # m/s, d(position)/dt as the bench's sensor derives it
float64 pressure_p       # Pa, absolute pressure in chamber P
float64 pressure_n       # Pa, absolute pressure in chamber N
