"""Guidance, feasibility post-processing and selection, and the planner that runs any model
(teacher, student, deployable) through the same samplers (paper sections IV-C3 to IV-C6)."""
