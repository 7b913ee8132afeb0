# The config of the committed full-pipeline recording (recordings/small.mcap): the default task with
# noise-free images, 8 calibration views and brisker motions, so that a
# whole run -- every 1 kHz state and command, every image -- fits in a few MB. Not the benchmark
# config: its figures are in the README under configs/default.yaml.
backend:
  kind: mujoco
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
