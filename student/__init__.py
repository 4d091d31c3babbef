"""The compact student: the SDD Planner family at a smaller size, distilled from the teacher."""
