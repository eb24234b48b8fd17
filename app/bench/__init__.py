"""The bench: its configuration (the bench file), building it (the simulated twin or the
real devices), the tool's mask in the camera's view, hand-eye calibration, one probe and
its figure, the numba kernels compiled ahead, and where commands may write files.

Imports only ``hardware`` and ``analysis``: the lowest package of ``app``."""
