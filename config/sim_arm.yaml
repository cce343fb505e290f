# sim_arm: the simulated KUKA arm carrying ctsdr_mount along its tool axis
# (docs/arm-interface.md). SI units; quaternion (x, y, z, w).
sim_arm:
  ros__parameters:
    world_frame: world                     # frame_id of arm_pose
    start_xyz_m: [0.6, 0.0, 0.3]           # reference mount pose (tool-axis position 0)
    start_quat_xyzw: [0.0, 0.7071067811865476, 0.0, 0.7071067811865476]   # tool axis along world +x
    tool_axis_in_mount: [0.0, 0.0, 1.0]    # the flange's +z
    min_position_m: -0.020
    max_position_m: 0.060
    max_speed_mps: 0.005
    default_speed_mps: 0.0015              # a goal without velocity (paper: 1.5 mm/s)
    rate_hz: 50.0
    idle_rate_hz: 20.0            # ... while the mount rests (shape_world max_pose_age_s 0.1 > 1 / 20 Hz)
