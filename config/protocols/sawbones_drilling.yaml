# Drilling in Sawbones (paper, Section III): the phantom is fixed and the arm aligned first;
# then the same cycle as free bending. The paper halved the drilled phantoms and measured
# R121, R53 and R46 for the R117, R50 and R39 tubes. With a phantom, each tube's
# drilled_radius_m (required) is the plan (shape_node, hence the supervisor's 2 mm margin)
# and the truth `ctsdr trial` evaluates each bag against (ctsdr evaluate --truth radius
# R46 by hand); in sim, mock_odisi drills along it (its drilling mode).
protocol: sawbones_drilling
description: drilling in Sawbones with the straight tube and the three curved tubes
phantom: Sawbones
tubes:
  - {name: R-inf, radius_m: 0.0, drilled_radius_m: 0.0}
  - {name: R117, radius_m: 0.117, drilled_radius_m: 0.121}
  - {name: R50, radius_m: 0.050, drilled_radius_m: 0.053}
  - {name: R39, radius_m: 0.039, drilled_radius_m: 0.046}
repeats: 3
arm: {straight_m: 0.015, step_m: 0.010}
stage: {travel_m: 0.050, step_m: 0.010}
speed_mps: 0.0015
drill_rpm: 320
record_s: 2.0
reverse: true
on_trip: abort
prompts:
  - fix the Sawbones phantom in its holder
  - align the arm with the phantom entry point (tool axis normal to the surface)
