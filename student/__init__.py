"""The compact student network and the distillation recipe. Built in the distillation issue (#5)."""
