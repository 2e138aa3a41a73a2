<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile for the AE-GDN suite (measured in ROS_ON_PIP.md):
     shared memory with 16 MiB segments so 640x480 rgb8 + 32FC1 pairs flow at 30 Hz,
     and UDPv4 restricted to the loopback address, so nothing leaves the machine. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
    <transport_descriptors>
        <transport_descriptor>
            <transport_id>aegdn_shm</transport_id>
            <type>SHM</type>
            <segment_size>16777216</segment_size>
            <port_queue_capacity>1024</port_queue_capacity>
        </transport_descriptor>
        <transport_descriptor>
            <transport_id>aegdn_udp_loopback</transport_id>
            <type>UDPv4</type>
            <interfaceWhiteList>
                <address>127.0.0.1</address>
            </interfaceWhiteList>
        </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="aegdn_participant" is_default_profile="true">
        <rtps>
            <userTransports>
                <transport_id>aegdn_shm</transport_id>
                <transport_id>aegdn_udp_loopback</transport_id>
            </userTransports>
            <useBuiltinTransports>false</useBuiltinTransports>
        </rtps>
    </participant>
</profiles>
