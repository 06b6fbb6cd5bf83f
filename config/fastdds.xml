<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile of the CDP stack: quicker discovery between processes started at
     different times (more, faster initial announcements), and periodic
     announcements often enough for short-lived tools. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="cdp_participant" is_default_profile="true">
    <rtps>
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
</profiles>
