"""Calibration of the camera rig from board images."""
