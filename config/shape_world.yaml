# shape_world: shape and tip in the arm's world frame (docs/safety.md).
# SI units; quaternions (x, y, z, w). The mounting values are placeholders until
# measured (CAD or hand-eye calibration): identity mount on the flange, ctsdr_base at the
# mount origin with its +x (insertion) along the flange's +z (the tool axis).
shape_world:
  ros__parameters:
    base_frame: ctsdr_base                 # frame_id of shape / tip (shape_node frame_id)
    mount_frame: ctsdr_mount               # arm_pose is the pose of this frame
    flange_frame: lbr_link_ee              # the KUKA flange (lbr_fri_ros2_stack)
    base_in_mount_xyz_m: [0.0, 0.0, 0.0]
    base_in_mount_quat_xyzw: [0.0, -0.7071067811865476, 0.0, 0.7071067811865476]
    mount_in_flange_xyz_m: [0.0, 0.0, 0.0]
    mount_in_flange_quat_xyzw: [0.0, 0.0, 0.0, 1.0]
    max_pose_age_s: 0.1                    # no arm_pose this close to a shape's stamp: refused
    pose_history_s: 2.0
    publish_static_tf: true                # only where tf2_ros is importable (native installs)
    diagnostics_period_s: 1.0
