<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for plen's 4 MB raw frames. The default shared-memory segment (512 KB) is
  smaller than one 2048x2048 frame, so same-host traffic would fall back to fragmented UDP.
  This profile gives the shared-memory transport a 64 MB segment (16 frames in flight) and
  keeps UDPv4 for other hosts. Use it with
    export FASTDDS_DEFAULT_PROFILES_FILE=<install>/share/plen_driver/config/fastdds_large_frames.xml
  (./plen sets it when the variable is unset).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>plen_shm_large</transport_id>
        <type>SHM</type>
        <segment_size>67108864</segment_size>
        <maxMessageSize>16777216</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>plen_udp</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>8388608</sendBufferSize>
        <receiveBufferSize>8388608</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="plen_large_frames" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>plen_shm_large</transport_id>
          <transport_id>plen_udp</transport_id>
        </userTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
