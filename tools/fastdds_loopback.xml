<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of this project's tests, demo and benchmarks: nothing
  leaves the machine.

  config/fastdds_large_data.xml (the installed profile) with UDP confined to
  the loopback interface: shared memory with a 16 MB segment (large clouds)
  and UDPv4 on 127.0.0.1 only. tools/ros_env.sh and test/conftest.py set
  FASTRTPS_DEFAULT_PROFILES_FILE to this file, beside
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST. Not installed: a robot's nodes use
  the installed profile, which lets drivers on other machines connect.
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
  <participant profile_name="lie_registration_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lie_registration_shm</transport_id>
        <transport_id>lie_registration_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
