# Free bending (paper, Section III): for each tube the arm inserts the straight 15 mm
# (10 + 5 mm), the stage pushes the NiTi tube 50 mm out in 10 mm steps; every step: drill
# up to 320 rpm, move at 1.5 mm/s, drill down to 0, record; then the same in reverse.
# Three repeats per tube. Truth: the tube's planned J (ctsdr evaluate --truth plan).
protocol: free_bending
description: free bending of the R117, R50 and R39 NiTi tubes (paper Table I, free bending)
tubes:
  - {name: R117, radius_m: 0.117}
  - {name: R50, radius_m: 0.050}
  - {name: R39, radius_m: 0.039}
repeats: 3
arm: {straight_m: 0.015, step_m: 0.010}
stage: {travel_m: 0.050, step_m: 0.010}
speed_mps: 0.0015
drill_rpm: 320
record_s: 2.0
reverse: true
on_trip: abort                 # or pause: ask the operator, reset the supervisor, repeat the step
prompts:
  - align the arm so the guide tube points along the tool axis, clear of obstacles
