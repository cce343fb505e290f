# supervisor: safety interlocks that stop the drill and the stage (docs/safety.md).
# SI units. Every parameter is read-only (set at start).
supervisor:
  ros__parameters:
    shape_timeout_s: 0.100        # no new shape for this long -> trip 'shape_timeout'
    tip_error_margin_m: 0.002     # tip_error above this -> 'tip_deviation' (paper: 2 mm)
    tip_error_frames: 3           # ... in this many consecutive samples (~96 ms at 31.25 Hz)
    tip_error_max_age_s: 0.5      # older tip_error samples are ignored
    max_refused_frames: 3         # strain frames without a shape within the window ->
    refused_window_s: 1.0         #   'strain_refused'
    arming: motion                # 'motion': armed while the stage moves or the drill spins; 'always'
    arm_insertion_speed_mps: 1.0e-5
    arm_drill_speed_rad_s: 0.5
    disarm_delay_s: 0.5           # stays armed this long after the drive went still
    restop_after_s: 1.0           # tripped and the drive active again: stop it again
    drive_node: drive_node        # whose ~/stop and ~/estop services it calls
    stop_timeout_s: 0.3           # ~/stop must answer within this, else ~/estop
    insertion_joint: ctsdr_insertion
    drill_joint: ctsdr_drill
    interrogator_state_topic: odisi_node/state   # '' = not watched
    strain_topic: strain          # '' = refusals not counted
    check_period_s: 0.02
    diagnostics_period_s: 1.0
