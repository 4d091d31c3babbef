"""The diffusion schedule and the samplers every model plans through (teacher, student, deployable)."""
