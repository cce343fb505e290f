# bag_recorder: one rosbag2 (MCAP) bag per trial (docs/bags.md).
# `ctsdr bringup` starts it idle; the trial runner (or `ros2 service call
# /bag_recorder/start std_srvs/srv/Trigger`) opens a bag per trial.
bag_recorder:
  ros__parameters:
    topics: [strain, tare, odisi_node/metadata, odisi_node/state, odisi_node/raw, joint_states,
             drive_node/state, drive_node/raw_rx, shape, shape_fiber, tip, planned_shape,
             tip_error, shape_error, /diagnostics, trial_events, /parameter_events,
             supervisor/events, supervisor/state, arm_pose, shape_world, tip_world]
    # whose parameters each bag stores (ctsdr.parameters.<node>): every node on the graph,
    # so the interlocks', the simulators' and a node started per tube are what a trial ran
    # under; the recorder's own are stored too
    parameter_nodes: ['*']
    # the state topics: the latest message of each opens every bag and every split file
    latched_topics: [tare, odisi_node/metadata, odisi_node/state, drive_node/state,
                     planned_shape, supervisor/state, supervisor/tripped, sim_arm/state]
    output_folder: bags            # relative to the working directory of bringup
    autostart: false               # a bag per trial, opened by ~/start
    flush_period_s: 0.2
    compression: none
    queue_limit_mb: 512
    subscription_depth: 100
    discovery_period_s: 0.5
    diagnostics_period_s: 1.0
