# shape_node parameters (SI units). See README "Shape reconstruction".
shape_node:
  ros__parameters:
    calibration_file: ''          # '' = the paper's calibration shipped with ctsdr
    base_s_m: 0.400               # fiber position of the instrument base [m]
    length_m: 0.045               # instrument length reconstructed [m] (paper: 45 mm)
    tip_direction: increasing_s   # or decreasing_s
    frame_id: ctsdr_base
    max_bridge_gauges: 3
    max_invalid_fraction: 0.2
    smoothing_window: 1           # gauges; 1 = off
    max_abs_strain_ue: 20000.0    # plausibility bound; a fiber breaks long before 2 %
    planned_enabled: false
    planned_straight_m: 0.015     # paper: 15 mm straight, then the arc
    planned_radius_m: 0.0         # 0 = straight (R-infinity); R39 = 0.039
    planned_bend_sign: 1
    stale_timeout_s: 1.0
    diagnostics_period_s: 1.0
