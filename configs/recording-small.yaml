# The config of the committed full-pipeline recording (recordings/small.mcap): the default task at
# half camera resolution, noise-free images, 8 calibration views and brisker motions, so that a
# whole run -- every 1 kHz state and command, every image -- fits in a few MB. Not the benchmark
# config: its figures are in the README under configs/default.yaml.
backend:
  kind: mujoco
scene:
  seed: 7
camera:
  width_px: 640
  height_px: 360
  fx_px: 320.0
  fy_px: 320.0
  noise_sigma_gl: 0.0
calibrate:
  n_views: 8
  min_views: 6
  speed_scale: 1.0
  settle_s: 0.02
scan:
  image_margin_px: 15.0
  speed_scale: 1.0
  settle_s: 0.05
approach:
  duration_s: 2.0
  final_duration_s: 1.0
insert:
  duration_s: 3.0
  hold_s: 0.2
  seat_speed_m_s: 0.001
