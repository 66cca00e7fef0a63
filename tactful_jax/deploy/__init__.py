"""Deployment: the distilled student in plain NumPy and the fixed-rate hardware loop.

`student` (artefact I/O, features, forward pass), `interfaces` (arm, hand, tactile array,
kinematics, clock) and `runtime` (the loop and its safety limits) import NumPy and the standard
library only, so that they run on a robot computer without JAX; `sim_robot` (the simulated
robot for tests and `tactful run`) needs the full package.
"""
