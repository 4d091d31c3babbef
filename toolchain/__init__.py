"""sdd-toolchain: distil, quantize, validate and gate the SDD diffusion trajectory planner.

The package owns the CLI (`sddt`), the drive-log format, the synthetic traffic simulator and the
dataset; the networks live in the sibling packages `teacher`, `student` and `quant`.
"""

__version__ = "0.1.0"
