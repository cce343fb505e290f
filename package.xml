<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ctsdr</name>
  <version>0.1.0</version>
  <description>
    Sensorized concentric tube steerable drilling robot (CT-SDR): OFDR strain streaming from a
    Luna ODiSI 6000, strain-to-shape reconstruction, and the insertion stage / drill drive.
  </description>
  <maintainer email="ctsdr@example.org">ctsdr developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every runtime import, by its rosdep key (test/test_package_deps.py checks it).
       fastcrc has no rosdep key: it is optional (pip), checksum.py falls back to a table. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-orjson</exec_depend>
  <!-- ctsdr_interrogator.protocol: the fast measurement decoder (pip: pysimdjson==7.0.2);
       optional in the code: without it measurements decode through orjson, slower -->
  <exec_depend>python3-pysimdjson-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- ctsdr_bag: MCAP writing with time-bounded chunks (pip: mcap==1.6.0) -->
  <exec_depend>python3-mcap-pip</exec_depend>
  <!-- ctsdr_bag.layout: metadata.yaml in rosbag2's YAML form (pip: ruamel.yaml==0.19.1) -->
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- pytest plugins that setup.cfg ([tool:pytest]) uses: timeout, and two workers (xdist) -->
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-pytest-xdist</test_depend>
  <!-- test/test_lint.py: mypy here; ruff has no rosdep key (pip: ruff==0.17.5,
       requirements-test.txt), and the test skips ruff where it is not installed. -->
  <test_depend>python3-mypy</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
