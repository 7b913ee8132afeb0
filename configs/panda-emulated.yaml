# The panda.yaml cell with the robot replaced by the FCI emulator: peghole starts it on a free
# loopback address, drives it with the same unmodified libfranka 0.9.2 (panda-python) in real time,
# and stops it at the end.  Behind the emulator is the MuJoCo cell (robot, workpiece, peg,
# eye-in-hand camera); its renders reach the camera driver through a librealsense software_device.
# Smaller than the default task (fewer calibration views, lower resolution) so that a whole run
# takes a few minutes: it is the CI test of the hardware path (tests/test_libfranka_pipeline.py).
backend:
  kind: libfranka_stub
  driver: fci_emulator
  robot_ip: auto
  realtime: ignore              # a development machine has no real-time kernel
  camera: emulated
  limit_rate: true
  cutoff_frequency_Hz: 1000.0
  load_mass_kg: 0.9
  lower_force_thresholds_N: [20, 20, 20, 25, 25, 25]
  upper_force_thresholds_N: [40, 40, 40, 50, 50, 50]
  auto_recover: false
  # A shared development or CI machine is no real-time PC: a period may wait up to 3 ms for a
  # late answer (the emulated robot's clock slows) before it counts as lost. 20 lost in a row
  # still abort (a 25 ms stall does), as on the robot.
  emulator_grace_ms: 3.0
recording:
  # On: the recorder encodes a motion's 1 kHz periods after the motion, never inside the
  # callback (a block took 45-75 ms there, a communication_constraints_violation on a robot).
  enabled: true
scene:
  seed: 7
camera:
  noise_sigma_gl: 0.0
calibrate:
  n_views: 8
  min_views: 6
  speed_scale: 1.0
  settle_s: 0.02
scan:
  speed_scale: 1.0
  settle_s: 0.05
approach:
  duration_s: 2.0
  final_duration_s: 1.0
  alignment_tolerance: 1.0e-5
  position_tolerance_m: 1.0e-4
insert:
  duration_s: 3.0
  hold_s: 0.2
  seat_speed_m_s: 0.001
