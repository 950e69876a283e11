# Simulation-only ground truth from the plant simulator, on /plant/truth.
# A hardware driver does not publish this.

std_msgs/Header header     # stamp: the simulated instant (same as ActuatorState)
uint64 sample              # the ActuatorState.sample it belongs to
float64 position           # m, true position
float64 velocity           # m/s, true velocity
float64 acceleration       # m/s^2, true acceleration
float64 pressure_p         # Pa, absolute, true chamber-P pressure
float64 pressure_n         # Pa, absolute, true chamber-N pressure
float64 friction_force     # N, dry plus viscous friction acting against motion
float64 supply_mass_flow   # kg/s, air drawn from the supply by both valves
float64 air_consumed       # kg, air drawn from the supply since start
float64 u_p_applied        # V, chamber-P valve opening after the valve dynamics
float64 u_n_applied        # V, chamber-N valve opening after the valve dynamics
