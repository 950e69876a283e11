# hosm_ros parameters: one section per node, in the --params-file format.
#
# Every parameter of every node (bag_player's are per replay: docs/replay.md), with its
# default; the unit and the allowed range in the comment. The nodes declare each
# parameter once (SPECS in hosm_ros/nodes/*.py, with description and range);
# test/test_nodes.py checks that this file agrees with those tables. Used by
# hosm-bringup (--params) and by hand:
#   plant_simulator --ros-args --params-file config/hosm.yaml -p timing:=lockstep
# hosm-bringup sets on top of it: timing, duration, seed, mass_factor and the
# start-up waits of plant_simulator, mode of controller, path and settings of
# bag_recorder, and use_sim_time:=true (lock-step) for all but the simulator; in
# real time, the real-time settings of config/realtime.yaml (hosm-bringup and the
# launch file both read it).

plant_simulator:
  ros__parameters:
    timing: realtime            # lockstep | realtime
    sampling_period: 0.001      # s, T (1e-5 .. 0.1)
    substeps: 5                 # RK4 steps per period (1 .. 1000)
    duration: 0.0               # s of simulated time, then exit 0; 0 = run until stopped
    lockstep_timeout: 2.0       # s (wall), lockstep: wait for a command before holding the last
    command_timeout: 0.005      # s, realtime: no new command for longer -> safe command 0 V; > sampling_period (1e-4 .. 10), settable at run time
    u_max: 10.0                 # V, commands with |u| above (or not finite) are rejected, never applied (0.1 .. 100)
    wait_for_subscribers: 1     # /actuator/state subscriptions needed before sample 0; 0 = none
    wait_for_subscriptions: ""  # 'NODE /TOPIC, ...': also wait for these nodes' subscriptions; "" = none
    graph_timeout: 0.0          # s, exit 1 if the graph is not connected by then; 0 = wait forever
    settle_time: 0.2            # s (wall), wait after the graph is connected, before sample 0
    realtime_priority: 0        # realtime: SCHED_FIFO priority of all its threads (1 .. 98); 0 = normal scheduling
    cpu_affinity: ""            # realtime: CPUs its threads may run on ('1', '0,2', '0-3'); "" = any
    lock_memory: false          # realtime: mlockall its memory
    nice: 0                     # realtime: niceness with realtime_priority 0 (-20 .. 19)
    spin_time: 0.00015          # s, realtime: spin on the CPU this long before each sample instant (0 .. 0.1); 0 = sleep to it
    progress_period: 1.0        # s (wall) between progress log lines; 0 = none
    mass_factor: 1.0            # moving mass / 32 kg (Table 1: 17-47 kg); 0.01 .. 100
    viscous_factor: 1.0         # viscous friction / 140 N/(m/s) (Table 1: 0.8-1.2)
    dry_friction_factor: 1.0    # dry friction / nominal (Table 1: 0.1-1.9)
    phi_factor: 1.0             # valve flow at u = 0, phi(p) / nominal (Table 1: 0.8-1.2)
    psi_factor: 1.0             # valve flow gain, psi(p, u) / nominal (Table 1: 0.85-1.15)
    noise: true                 # sensor noise and quantization
    seed: 0                     # sensor noise seed (0 .. 2^31 - 1)
    plant: bench                # plant preset: bench (valve lag, rate limit, 1 period delay) | paper (model (1))
    valve_bandwidth: -1.0       # Hz, second-order valve lag; 0 = none; -1 = the preset's (bench 100, paper 0)
    valve_rate_limit: -1.0      # V/s, spool speed limit of the valve lag; 0 = none; -1 = the preset's (bench 4000)
    delay: -1                   # sampling periods of transport delay (0 .. 100); -1 = the preset's (bench 1, paper 0)
    conductance: 5.0e-08        # m^3/(s Pa), valve sonic conductance at |u| = u_max (ISO 6358)
    p_supply: 700000.0          # Pa, absolute supply pressure (1.5e5 .. 2e6)
    y0: -0.125                  # m, initial position, 0 = mid-stroke (-0.25 .. 0.25)
    p_p0: 285000.0              # Pa, absolute initial chamber-P pressure (1e5 .. 2e6)

controller:
  ros__parameters:
    mode: siso                  # siso (eqs 31-32) | mimo (eqs 34-42)
    gains_file: gains_default.csv  # gain table: a path, or a file name in hosm_ros' config/
    alpha: 520.0                # m/s^3, SISO switching gain, eq (32)
    alpha_1: 300.0              # m/s^3, MIMO position switching gain, eq (41)
    alpha_2: 400000.0           # Pa/s, MIMO pressure switching gain, eq (41)
    sampling_period: 0.001      # s, T the gain table is checked against (1e-5 .. 0.1)
    u_max: 10.0                 # V, input limit +-u_max (0.1 .. 100)
    law: implicit               # explicit (the paper's sign(S)) | implicit (the sign solved one horizon ahead)
    implicit_horizon: 0.02      # s, h of the implicit law on the position surface (>= sampling_period)
    pressure_horizon: 0.015     # s, h_2 of the implicit law on the MIMO pressure surface (>= sampling_period)
    acceleration_source: model  # derivative | filtered | levant | model (force balance + velocity observer)
    acceleration_cutoff: 200.0  # Hz, cut-off of the 'filtered' acceleration
    levant_lipschitz: 200.0     # m/s^3, Lipschitz constant L of the 'levant' differentiator
    model_cutoff: 75.0          # Hz, bandwidth of the 'model' acceleration's velocity observer
    disturbance_ratio: 0.5      # |disturbance| / alpha of the holdability check (0 .. 0.999)
    valve_bandwidth: 100.0      # Hz, valve lag the holdability check assumes (0: ideal valves)
    loop_delay: 1               # sampling periods of delay the holdability check assumes
    realtime_priority: 0        # SCHED_FIFO priority of all its threads off sim time (1 .. 98); 0 = normal scheduling
    cpu_affinity: ""            # off sim time: CPUs its threads may run on ('1', '0,2', '0-3'); "" = any
    lock_memory: false          # off sim time: mlockall its memory
    nice: 0                     # off sim time: niceness with realtime_priority 0 (-20 .. 19)
    force_table: false          # accept a table the sampled loop cannot hold (warning, no exit)
    state_timeout: 0.005        # s, state watchdog, real time only: safe command after this silence (2 T .. 1); run-time settable
    position_margin: 0.01       # m, a state's position may exceed the stroke -0.25 .. 0.25 m by this (0 .. 0.1); run-time settable
    velocity_max: 3.0           # m/s, largest valid |velocity| of a state (0.01 .. 100); run-time settable
    pressure_min: 50000.0       # Pa, absolute, smallest valid chamber pressure of a state (0 .. 1e7); run-time settable
    pressure_max: 800000.0      # Pa, absolute, largest valid chamber pressure of a state, above pressure_min (0 .. 1e7); run-time settable
    autostart: true             # configure + activate at start; false: unconfigured until ~/change_state

reference:
  ros__parameters:
    y_low: -0.125               # m, lower rest position (-0.25 .. 0.25)
    y_high: 0.125               # m, upper rest position (-0.25 .. 0.25)
    v_max: 0.6                  # m/s, velocity limit of the moves
    a_max: 2.2                  # m/s^2, acceleration limit of the moves
    rest_initial: 1.0           # s, rest at y_low before the first move
    rest_middle: 2.0            # s, rest at y_high between the up and down moves
    rest_final: 1.2             # s, rest at y_low after each down move
    cycles: 1                   # up-rest-down-rest cycles (1 .. 1e6)
    p_center: 285000.0          # Pa, absolute chamber-P pressure reference at rest (1e5 .. 7e5)
    kappa: 0.75                 # share of the nominal force m a + b v given to chamber P
    sampling_period: 0.001      # s, T of the reference samples: the simulator's
    lookahead: 0.05             # s, how far ahead of its instant a sample is published
    start_delay: 0.0            # s, initial rest before the task (whole periods)
    wait_for_subscribers: 0     # real time: publish once /reference has this many subscriptions
    realtime_priority: 0        # real time: SCHED_FIFO priority of all its threads (1 .. 98); 0 = normal scheduling
    cpu_affinity: ""            # real time: CPUs its threads may run on ('1', '0,2', '0-3'); "" = any
    lock_memory: false          # real time: mlockall its memory
    nice: 0                     # real time: niceness with realtime_priority 0 (-20 .. 19)

bag_recorder:
  ros__parameters:
    path: ""                    # output .mcap file or bag directory, must not exist; required
    storage: file               # file (one .mcap) | directory (rosbag2 bag, split files)
    max_bag_size: 0             # bytes, directory: new file at this size; 0 = no limit
    max_bag_duration: 0.0       # s, directory: new file after this much log time; 0 = no limit
    topics: [/actuator/state, /actuator/command, /reference, /controller/status, /plant/truth,
             /diagnostics, /clock]  # recorded as soon as each has a publisher
    settings: "{}"              # JSON object of the run's settings, stored in the bag
    queue_depth: 1000           # messages, keep-last depth of each subscription (1 .. 100000)
    realtime_priority: 0        # off sim time: SCHED_FIFO priority of all its threads (1 .. 98); 0 = normal scheduling
    cpu_affinity: ""            # off sim time: CPUs its threads may run on ('1', '0,2', '0-3'); "" = any
    lock_memory: false          # off sim time: mlockall its memory
    nice: 0                     # off sim time: niceness with realtime_priority 0 (-20 .. 19)

hardware_driver:              # instead of plant_simulator, on a bench (docs/hardware-contract.md)
  ros__parameters:
    backend: udp                # I/O backend of the board (udp: fake_daq or a board speaking its datagrams)
    daq_address: 127.0.0.1      # IPv4 address of the board
    daq_port: 61100             # UDP port the board receives commands on and sends from (1 .. 65535)
    local_port: 61101           # UDP port the driver receives samples on (1 .. 65535)
    calibration_file: calibration_default.yaml  # sensor volts to SI, command volts to DAC counts
    command_timeout: 0.005      # s, watchdog: no command for longer -> safe command 0 V; > sampling_period (1e-4 .. 10), settable at run time
    sampling_period: 0.001      # s, the board's sampling period T (1e-5 .. 0.1)
    u_max: 10.0                 # V, commands above (or not finite) are rejected, never written (0.1 .. 100); settable at run time
    realtime_priority: 0        # SCHED_FIFO priority of all its threads (1 .. 98); 0 = normal scheduling
    cpu_affinity: ""            # CPUs its threads may run on ('1', '0,2', '0-3'); "" = any
    lock_memory: false          # mlockall its memory
    nice: 0                     # niceness with realtime_priority 0 (-20 .. 19)
    autostart: true             # configure + activate at start; false: unconfigured until ~/change_state
