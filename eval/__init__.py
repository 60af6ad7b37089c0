"""Evaluation: segmentation benchmark and the closed-loop robotic scan (``usseg-eval``)."""
