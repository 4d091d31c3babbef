"""Precision policy, observers, calibration and INT8/FP16 modules."""
