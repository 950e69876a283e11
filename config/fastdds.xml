<?xml version="1.0" encoding="UTF-8" ?>
<!--
  hosm_ros: the Fast DDS profiles of every hosm_ros node (Fast DDS 2.14, the Jazzy wheels'
  rmw_fastrtps_cpp). The nodes name this file in FASTRTPS_DEFAULT_PROFILES_FILE before
  rclpy.init unless that variable is set already (a user's own profile wins: copy both
  settings into it). ROS's QoS (history, depth, reliability, durability) still comes
  from hosm_ros/qos.py; only these two differ from Fast DDS's defaults.
  docs/realtime.md, "Discovery" and "The 1 Hz silences", has the measurements.

  1. Initial announcements (participant). Fast DDS sends 5 participant announcements
  100 ms apart, then one every 3 s (leaseDuration_announcementperiod). The first ones are
  not reliable and reach only the participants up at the time; when the graph's
  processes start together, a pair that misses them finds each other only at the next
  3 s announcement. Measured (2026-12-23, 6 processes started over 1 s, 3 trials): 2.8-3.9
  s to discover for some pair in every trial; a launched recorder subscribed to
  /reference 2.7 s after the loop had started. With 30 announcements 100 ms apart (3 s
  after each start; then the same 3 s period): at most 1.1 s in 4 trials, within the
  spread of the starts.

  2. Heartbeat period (every data writer): 100 ms instead of 3 s. A reliable writer
  keeps each sample until every reader has acknowledged it, and readers acknowledge
  when a heartbeat asks. Between periodic heartbeats Fast DDS piggybacks one only when
  the history is full or the send buffer's worth of bytes has gone out
  (StatefulWriter::send_heartbeat_piggyback_nts_, v2.14.5): about every 1000 samples of
  the loop's 1000-deep topics, once a second. The acknowledgment of those 1000 then
  removes them newest first (StatefulWriter::check_acked_status; VOLATILE writers:
  DataWriterImpl::onWriterChangeReceivedByAll -> remove_change_g), each found by a
  linear search from the oldest (History::find_change_nts): O(n^2), 3-4.6 ms of the
  writer's receive thread, the thread that also brings that process its states or
  commands. The controller missed 2-4 states about once a second and the driver's
  watchdog tripped (perf, 2026-12-23). At 100 ms the batches are 100 samples, about
  100 x cheaper; a reader's acknowledgment also comes within 0.1 s instead of 3 s
  (Publisher.wait_for_all_acked: the simulator's end).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="hosm_ros" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>30</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="hosm_ros_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
