<?xml version="1.0" encoding="UTF-8" ?>
<!-- The ROS 2 bridge's Fast DDS profile (services/ros2/node.py; docs/ros2.md, "QoS"), used when
     the environment names no profile file of its own (FASTDDS_DEFAULT_PROFILES_FILE).

     In lockstep the bridge waits until every reliable reader has acknowledged a tick's
     messages. A reader acknowledges when the writer's heartbeat asks; Fast DDS's default
     heartbeat period is 3 s, so each tick waited up to 3 s. With 1 ms, the wait is a round
     trip (about 7 ms on loopback, most of it the reader's own heartbeat_response_delay).
     A writer sends periodic heartbeats only while something is unacknowledged: an idle bridge
     sends none. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <data_writer profile_name="hil_bridge_writer" is_default_profile="true">
      <times>
        <heartbeat_period><sec>0</sec><nanosec>1000000</nanosec></heartbeat_period>
      </times>
    </data_writer>
  </profiles>
</dds>
