"""Planning metrics (NAVSIM / nuPlan family), the closed-loop simulator, baselines and `sddt evaluate`."""
