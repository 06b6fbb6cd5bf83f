<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile of the CDP stack (docs/networking.md; measured by bench/bench_hosts.py).
     Discovery: quicker between processes started at different times, periodic announcements
     often enough for short-lived tools, and a lease that outlasts a short link cut.
     Transports: shared memory between processes of one host (unchanged), and UDP sized for
     real networks: datagrams that fit one Ethernet frame, socket buffers that hold a burst
     of episodes or a whole policy, and a faster repair of lost fragments. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>cdp_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>cdp_udp</transport_id>
      <type>UDPv4</type>
      <!-- The default 64 KB datagram is ~44 Ethernet frames: lose one and the whole datagram
           is lost, so at 5% frame loss nine in ten 64 KB datagrams never arrive and a
           545 KB policy almost never does. 1400 bytes fit one frame (1500 MTU less IP, UDP
           and RTPS headers): a lost frame costs one fragment, which is resent alone. -->
      <maxMessageSize>1400</maxMessageSize>
      <!-- 4 MB (default 212 KB, which overflowed on a clean link when a policy and a burst of
           episodes met). Linux caps this at net.core.rmem_max / wmem_max; README says how
           to raise them. -->
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="cdp_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>cdp_shm</transport_id>
        <transport_id>cdp_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>10</count>
            <period>
              <sec>0</sec>
              <nanosec>50000000</nanosec>
            </period>
          </initialAnnouncements>
          <!-- Periodic announcements every 0.5 s (default 3 s): a short-lived process such
               as the ros2 command then sees existing nodes in under a second. -->
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
          <!-- A peer unheard of for 60 s (default 20 s) is dropped, and with it the samples
               its readers had not yet acknowledged. 60 s lets reliable delivery carry
               episodes and policies across a link cut of up to a minute (tested with a 30 s
               cut between network namespaces); a killed node is still seen at once by
               its supervisor, which restarts it. -->
          <leaseDuration>
            <sec>60</sec>
          </leaseDuration>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <!-- Reliable writers (episodes, policies, service replies) announce what they hold every
       100 ms (default 3 s), so a reader learns of a lost fragment and asks for it within
       a tenth of a second instead of seconds. -->
  <data_writer profile_name="cdp_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
