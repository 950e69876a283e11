# hosm_ros real-time settings: one overlay for both start-up paths.
#
# hosm-bringup --timing realtime and launch/hosm.launch.py (timing:=realtime) pass this
# file after config/hosm.yaml, so these values win; in lock-step neither applies it.
# By hand: plant_simulator --ros-args --params-file config/hosm.yaml --params-file
# config/realtime.yaml. Same format and parameters as config/hosm.yaml
# (hosm_ros/nodes/spinning.py REALTIME_SPECS: realtime_priority 0 .. 98, cpu_affinity
# as taskset writes CPU lists, lock_memory, nice -20 .. 19 with realtime_priority 0);
# docs/realtime.md explains the choices.
#
# Priorities: the loop (simulator or hardware driver, and the controller) at 40, above
# everything a robot's computer does at normal priority; the reference at 30 and the
# recorder at 20, below the loop, so that the loop's threads always preempt them, and
# above normal work, so that it cannot hold them back: the controller needs the
# reference's samples, and every publisher of the loop takes a lock in each
# subscriber's shared-memory port (Fast DDS's SharedMemGlobal::Port::try_push), which
# a subscriber preempted by normal work would hold.
#
# Every SCHED_FIFO thread of a CPU shares the kernel's real-time budget, 950 ms of each
# second by default (sched_rt_runtime_us): once they have used it, the kernel stops them
# all there, the loop's included, until the second ends. On a machine where the graph
# comes near it (docs/realtime.md, "The kernel's real-time limit"), the recorder at
# realtime_priority 0 and nice -10 spends none of it, at the price of a worse worst-case
# latency beside busy normal-priority work.

plant_simulator:
  ros__parameters:
    realtime_priority: 40
    cpu_affinity: ""            # "" = any CPU (on 2 cores pinning leaves the loop one core)
    lock_memory: true

hardware_driver:
  ros__parameters:
    realtime_priority: 40
    cpu_affinity: ""
    lock_memory: true

controller:
  ros__parameters:
    realtime_priority: 40
    cpu_affinity: ""
    lock_memory: true

reference:
  ros__parameters:
    realtime_priority: 30
    cpu_affinity: ""
    lock_memory: true

bag_recorder:
  ros__parameters:
    realtime_priority: 20
    cpu_affinity: ""
    lock_memory: false          # its buffers are not on the loop's path; a long recording's pages need not be pinned
