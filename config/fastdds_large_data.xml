<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds (lie_registration).

  rmw_fastrtps's default shared-memory segments are 512 KB; best-effort
  PointCloud2 messages larger than about 0.5 MB between processes on one
  machine are then mostly lost (benchmarks/bench_node.py measured 50-70 % lost
  for 0.7 MB and 3.6 MB clouds even with no processing). This profile gives
  shared memory a 16 MB segment and keeps UDPv4 on every interface, so drivers
  and nodes on other machines still connect as with the default transports.

  Use: `ros2 launch lie_registration registration.launch.py large_data:=true`
  (sets FASTRTPS_DEFAULT_PROFILES_FILE for every process it starts), or
  export FASTRTPS_DEFAULT_PROFILES_FILE=<this file> before starting the node
  and the processes that publish its clouds.
  Installed as share/lie_registration/config/fastdds_large_data.xml.
  This project's tests and tools use tools/fastdds_loopback.xml instead
  (the same segment, UDP on the loopback interface only).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lie_registration_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lie_registration_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lie_registration_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lie_registration_shm</transport_id>
        <transport_id>lie_registration_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
