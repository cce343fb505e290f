# sim_stage (no ROS node: a simulated drive Arduino on a pty). `sim_stage --config config/sim_stage.yaml`
link: /tmp/ctsdr-stage          # stable symlink to the pty; give drive_node port:=/tmp/ctsdr-stage
start_mm: 5.0                   # carriage above the min limit switch at power-up, mm
