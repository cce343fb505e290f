# The arm interface the trial runner commands (docs/arm-interface.md): read by `ctsdr trial`
# and `ctsdr demo` (--arm-config FILE for another file). Not a ROS parameter file: the
# arm's node is not ours in the lab. sim: sim_arm serves it; lab: an adapter to
# lbr_fri_ros2_stack or the lab's controller serves it under its own names.
arm_interface:
  node: sim_arm          # the names below default to /<node>/<name>
  tool_command: ''       # '' = /<node>/tool_command; else an absolute topic name
  tool_state: ''         # '' = /<node>/tool_state
  state: ''              # '' = /<node>/state
  stop: ''               # '' = /<node>/stop (std_srvs/Trigger)
