<?xml version="1.0" encoding="UTF-8" ?>
<!--
  hosm_ros: the Fast DDS participant profile of every hosm_ros node (Fast DDS 2.14, the
  Jazzy wheels' rmw_fastrtps_cpp). The nodes name it in FASTRTPS_DEFAULT_PROFILES_FILE
  before rclpy.init unless that variable is set already (a user's own profile wins:
  copy this setting into it). Only discovery differs from Fast DDS's defaults.

  Initial announcements: Fast DDS sends 5 participant announcements 100 ms apart, then
  one every 3 s (leaseDuration_announcementperiod). Those first announcements are not
  reliable and reach only the participants that are up at the time; when the four
  processes of the graph start together, a pair that misses them finds each other only
  at the next 3 s announcement. Measured here (2026-12-23, 6 processes started over
  1 s, 3 trials): 3.3-3.9 s to discover for some pair in every trial; a recorder that
  subscribed to /reference 2.7 s after the loop had started (ros2 launch, real time).
  With 30 announcements 100 ms apart (3 s after each start; the 3 s period afterwards,
  so no more traffic once up): at most 1.1 s in 4 trials, within the spread of the
  starts. docs/realtime.md, "Discovery".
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
</profiles>
