# shape_node parameters (SI units). See docs/shape.md.
shape_node:
  ros__parameters:
    calibration_file: ''          # '' = the paper's calibration shipped with ctsdr
    base_s_m: 0.400               # shape_fiber view: fiber position of its base [m]
    length_m: 0.045               # shape_fiber view: length reconstructed [m]
    tip_direction: increasing_s   # or decreasing_s
    frame_id: ctsdr_base          # deployed shape: body-fixed, origin at the guide exit
    fiber_frame_id: ctsdr_fiber_base
    tip_s_m: 0.445                # fiber position of the instrument tip [m]
    exit_s_at_zero_m: 0.445       # guide exit on the fiber at zero stage insertion [m]
    travel_m: 0.050               # stage travel out of the guide [m] (paper: 50 mm)
    insertion_source: joint_states   # or fixed (fixed_insertion_m)
    fixed_insertion_m: 0.0
    insertion_joint: ctsdr_insertion
    joint_states_timeout_s: 0.5   # older joint state = stale: no deployed shape
    max_bridge_gauges: 3
    max_invalid_fraction: 0.2
    smoothing_window: 1           # gauges; 1 = off
    max_abs_strain_ue: 20000.0    # plausibility bound; a fiber breaks long before 2 %
    planned_enabled: false
    planned_straight_m: 0.015     # paper: 15 mm straight (the guide, behind the exit), then the arc
    planned_radius_m: 0.0         # 0 = straight (R-infinity); R39 = 0.039
    planned_bend_sign: 1
    stale_timeout_s: 1.0
    diagnostics_period_s: 1.0
