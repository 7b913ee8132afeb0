"""Backend-neutral description of the simulated world: robot description, tool frames (peg, camera
mount), the speckled workpiece, the calibration target, placement and ground truth."""
