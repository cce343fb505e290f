# A short simulated trial for tests and a quick look: one tube, one repeat, 20 mm of
# stage travel. `ctsdr trial config/protocols/sim_short.yaml --yes --time-scale 5`.
protocol: sim_short
description: short simulated free-bending trial (R117, one repeat)
tubes:
  - {name: R117, radius_m: 0.117}
repeats: 1
arm: {straight_m: 0.015, step_m: 0.010}
stage: {travel_m: 0.020, step_m: 0.010}
speed_mps: 0.0015
drill_rpm: 320
record_s: 2.5
reverse: true
on_trip: abort
prompts: [align the arm]
