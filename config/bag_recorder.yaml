# bag_recorder: one rosbag2 (MCAP) bag per trial (docs/bags.md).
# `ctsdr bringup` starts it idle; the trial runner (or `ros2 service call
# /bag_recorder/start std_srvs/srv/Trigger`) opens a bag per trial.
bag_recorder:
  ros__parameters:
    topics: [strain, tare, odisi_node/metadata, odisi_node/state, odisi_node/raw, joint_states,
             drive_node/state, drive_node/raw_rx, shape, shape_fiber, tip, planned_shape,
             tip_error, shape_error, /diagnostics, trial_events, /parameter_events,
             supervisor/events, supervisor/state, arm_pose, shape_world, tip_world]
    # whose parameters each bag stores (ctsdr.parameters.<node>): the interlocks' settings
    # and the simulator's are what a trial ran under; a node not running (mock_odisi,
    # sim_arm in the lab) is skipped
    parameter_nodes: [odisi_node, shape_node, drive_node, supervisor, mock_odisi, sim_arm]
    output_folder: bags            # relative to the working directory of bringup
    autostart: false               # a bag per trial, opened by ~/start
    flush_period_s: 0.2
    compression: none
    queue_limit_mb: 512
    subscription_depth: 100
    discovery_period_s: 0.5
    diagnostics_period_s: 1.0
