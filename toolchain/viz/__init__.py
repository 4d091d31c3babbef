"""Seeing what the planner does: BEV renders (OpenCV, PNG), rerun recordings (.rrd) and the
Foxglove scene of a plan file."""
