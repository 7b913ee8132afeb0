# A real cell: a Panda (system 4.x, FCI protocol version 5) driven by libfranka 0.9.2 through
# panda-python, and a D435 on the flange (IR 1 = left, IR 2 = right, Y8, emitter off).
# Install: pip install 'peghole[panda]'.  Check the cell first: peghole check -c configs/panda.yaml
# Run on the robot's real-time PC (realtime: enforce refuses to control without a PREEMPT_RT kernel).
backend:
  kind: libfranka_stub
  driver: panda_py
  robot_ip: 172.16.0.2          # the control box's FCI address (Desk > Settings > Network)
  realtime: enforce
  camera: realsense
  camera_serial: null           # the first D435 found; set it when several are connected
  camera_fps: 30
  # libfranka's rate limiter keeps each command consistent with the robot's dq_d/ddq_d when the
  # PC missed a period (the robot extrapolates it); its 100 Hz low-pass lags the command ~1.6 ms
  # and stays off (1000 Hz = off). tools/bench_libfranka.py measures both.
  limit_rate: true
  cutoff_frequency_Hz: 1000.0
  # The hand frame (Franka Hand, 103.4 mm, -45 deg) is the end effector set in Desk; peghole reads
  # F_T_EE from the robot state and works on the flange (O_T_EE * inv(F_T_EE)).
  joint_impedance_Nm_per_rad: [3000, 3000, 3000, 2500, 2500, 2000, 2000]
  lower_torque_thresholds_Nm: [20, 20, 18, 18, 16, 14, 12]
  upper_torque_thresholds_Nm: [40, 40, 36, 36, 32, 28, 24]
  lower_force_thresholds_N: [20, 20, 20, 25, 25, 25]
  upper_force_thresholds_N: [40, 40, 40, 50, 50, 50]
  load_mass_kg: 0.9             # peg, camera and its mount (the hand itself is Desk's)
  load_com_m: [0.0, 0.0, 0.06]
  load_inertia_kgm2: [0.002, 0, 0, 0, 0.002, 0, 0, 0, 0.001]
  auto_recover: false           # after a reflex the operator confirms the recovery on the terminal
scene:
  seed: 0
calibrate:
  speed_scale: 0.3
scan:
  speed_scale: 0.3
