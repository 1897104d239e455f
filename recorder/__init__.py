"""Capture, the SESSION format and the rig/calibration model: the lowest layer (no torch)."""
