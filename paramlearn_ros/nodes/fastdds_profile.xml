<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS settings of the paramlearn processes (rmw_fastrtps loads them as the default
  profiles; ros_messages.use_discovery_profile points FASTRTPS_DEFAULT_PROFILES_FILE here
  unless the user set a profiles file). Discovery stays where ROS_AUTOMATIC_DISCOVERY_RANGE
  puts it (LOCALHOST: 127.0.0.1 only); the transports are Fast DDS's defaults, SHM and UDPv4.

  - leaseAnnouncement 0.1 s (default 3 s): a participant that starts (a command line client)
    and misses the first announcement of a node otherwise waits for its next one, up to 3 s.
  - UDP socket buffers of 1 MiB (Linux default 208 KiB): a new participant receives the
    endpoints of every node at once, and a default buffer drops part of that burst; what is
    lost is only resent after a heartbeat period.
  - max_blocking_time 1 s (default 0.1 s): a service answers a client whose response reader
    it has not matched yet by waiting up to this long for the match, then drops the answer
    ("client will not receive response"); a client sees the server before the server sees it.
  - heartbeatPeriod 0.1 s (default 3 s): a reliable writer announces what a reader has not
    acknowledged this often, so a sample the reader dropped (a request that came before the
    server matched the client's writer, a reply lost in a full buffer) is sent again within
    0.1 s, not 3 s. Heartbeats are sent only while samples are unacknowledged.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>paramlearn_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>paramlearn_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>1048576</sendBufferSize>
      <receiveBufferSize>1048576</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="paramlearn_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>paramlearn_shm</transport_id>
        <transport_id>paramlearn_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>100000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="paramlearn_writer" is_default_profile="true">
    <qos>
      <reliability>
        <max_blocking_time>
          <sec>1</sec>
          <nanosec>0</nanosec>
        </max_blocking_time>
      </reliability>
    </qos>
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
