"""usseg: ultrasound vessel segmentation and closed-loop robotic vessel screening.

Core library: geometry and calibration (Eq. 2-3), phantom, B-mode simulator,
dataset format. Application folders (data_tools/, train/, eval/) build on it
and never import each other.
"""

__version__ = "0.1.0"
