<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds on one machine (lie_registration).

  With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps uses shared memory
  with 512 KB segments plus UDP; best-effort PointCloud2 messages larger than
  about 0.5 MB are then mostly lost (benchmarks/bench_node.py measured 50-70 %
  lost for 0.7 MB and 3.6 MB clouds even with no processing). This profile gives
  shared memory a 16 MB segment and keeps UDP on the loopback interface only, so
  nothing leaves the machine either way.

  Use: export FASTRTPS_DEFAULT_PROFILES_FILE=<path to this file> before starting
  the node and its publishers (tools/ros_env.sh does it for make test/demo/bench).
  Installed as share/lie_registration/config/fastdds_large_data.xml.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lie_registration_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lie_registration_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lie_registration_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lie_registration_shm</transport_id>
        <transport_id>lie_registration_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
