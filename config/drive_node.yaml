# drive_node: insertion stage and drill (docs/drive.md). SI units throughout.
drive_node:
  ros__parameters:
    port: /dev/ttyUSB0            # read-only; sim_stage prints its own port path
    baud: 115200
    reply_timeout_s: 0.1
    retries: 3
    heartbeat_period_s: 0.1
    watchdog_ms: 250              # device comm watchdog
    status_rate_hz: 50.0          # status poll = joint_states rate while moving, drilling or commanded
    idle_status_rate_hz: 10.0     # ... and while the drive rests (1 s after its last command or motion)
    reconnect_period_s: 1.0
    insertion_joint: ctsdr_insertion
    drill_joint: ctsdr_drill
    lock_joystick: true
    soft_limit_min_m: 0.0
    soft_limit_max_m: 0.065       # 15 mm straight + 50 mm curved (paper, free-bending protocol)
    max_speed_mps: 0.005
    insertion_speed_mps: 0.0015   # 1.5 mm/s (paper)
    accel_mps2: 0.01
    homing_speed_mps: 0.002
    step_m: 0.010                 # 10 mm per step command (paper)
    drill_speed_rad_s: 33.510321638291124     # 320 rpm (paper)
    max_drill_speed_rad_s: 41.88790204786391  # 400 rpm
    drill_accel_rad_s2: 67.02064327658225     # 640 rpm/s: 0 -> 320 rpm in 0.5 s
    require_supervisor: true      # no supervisor on the graph: insertion with the drill on refused
    supervisor_state_topic: /supervisor/state
