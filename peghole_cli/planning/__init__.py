"""View planning on the robot: which camera poses the arm reaches (IK), in which order, and the
plans of the calibrate and scan stages."""
