<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for lapnav: large images/clouds over shared memory, UDP only on loopback (nothing leaves
     this machine). Selected with FASTDDS_DEFAULT_PROFILES_FILE / FASTRTPS_DEFAULT_PROFILES_FILE for LOCALHOST
     discovery (the default); fastdds_profile_net.xml for SUBNET or static peers (lapnav_ros/discovery.py). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lapnav_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lapnav_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lapnav_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lapnav_shm</transport_id>
        <transport_id>lapnav_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
