# mock_odisi: simulated ODiSI streaming server measuring the CT-SDR sensing assembly.
# Defaults match shape_node: 0.65 mm pitch, tip at s = 0.445 m, guide exit at 0.445 - q.
mock_odisi:
  ros__parameters:
    host: 127.0.0.1
    port: 50000
    channel: 1
    rate_hz: 31.25
    gauge_count: 1000            # up to 38500; 25800 = a 16.8 m ODiSI 6104 sensor
    gauge_pitch_m: 0.00065
    first_gauge_s_m: 0.0
    lead_in_m: 0.25
    tip_s_m: 0.445               # fiber position of the instrument tip
    exit_s_at_zero_m: 0.445      # guide tube exit on the fiber at zero stage insertion
    travel_m: 0.050              # stage travel: NiTi tube pushed out of the guide (paper)
    straight_m: 0.015            # the J's straight run = the guide, behind its exit
    tube_radius_m: 0.050         # R39 0.039, R50 0.050, R117 0.117, 0 = straight
    bend_sign: 1
    calibration_file: ''         # empty: the paper's calibration
    ideal: false                 # true: no sensitivity loss, ramp, noise or nulls
    sensitivity: 0.9             # loose fit: reconstructed radius = R / sensitivity
    transition_m: 0.010          # linear strain ramp instead of a step
    noise_ue: 3.0
    null_probability: 0.001
    seed: 0
    # drilling mode (docs/interrogator.md, mock_odisi: which values are the paper's and which are ours)
    drilling: false              # true: Sawbones drilling; can be switched at run time
    phantom_entry_m: 0.0         # stage insertion where the tip enters bone; 0 = the paper
    drilled_radius_m: -1.0       # < 0: the paper's (R117->R121, R50->R53, R39->R46); 0 = straight
    vibration_ue: 20.0           # ours: amplitude at 320 rpm, at the rotation frequency
    tissue_noise_ue: 10.0        # ours: tool-tissue noise SD on the gauges in bone
    drill_spin_threshold_rad_s: 0.5
    drill_joint_name: ctsdr_drill  # joint_states velocity [rad/s] = the drill speed
    drill_speed_rad_s: 0.0       # used without joint_states
    joint_name: ctsdr_insertion
    joint_states_timeout_s: 1.0
    insertion_m: 0.050           # used without joint_states; full travel
    profile_period_s: 0.0        # > 0: scripted triangle insertion instead
    faults: ['']                 # e.g. ['garbage@100', 'disconnect@300']
    inject_fault: ''
    sequence_start: -1           # -1: follow the wall clock, as the instrument does
    decimals: 2
    export_file: ''              # an ODiSI export (.tsv) to stream instead of the model
    replay_speed: 1.0
    diagnostics_period_s: 1.0
