<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ude_piezo_control</name>
  <version>0.1.0</version>
  <description>
    Output-feedback UDE tracking control (Dai, Ren and Zhong) of a simulated PI P-753
    piezoelectric nanopositioning stage: pure numerical core, rclpy nodes, MCAP recording and
    offline error analysis.
  </description>
  <maintainer email="dev@ude-piezo-control.invalid">ude_piezo_control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- rosdep keys: python3-<name> where Debian/Ubuntu package the library, <name>-pip keys
       where only PyPI has it (test/unit/test_declared_dependencies.py says which were checked
       against ros/rosdistro). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python-control-pip</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
