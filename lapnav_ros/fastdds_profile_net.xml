<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for lapnav across hosts (e.g. depth_node on a GPU host): the same 32 MiB shared memory as
     fastdds_profile.xml for processes on one host, and UDP on every interface for the others.
     Chosen instead of fastdds_profile.xml when ROS_AUTOMATIC_DISCOVERY_RANGE is SUBNET / SYSTEM_DEFAULT or
     ROS_STATIC_PEERS is set (lapnav_ros/discovery.py, .venv/lapnav-env.sh, scripts/run_graph.sh). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lapnav_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lapnav_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="lapnav_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>lapnav_shm</transport_id>
        <transport_id>lapnav_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
