"""Shortest paths of a car-like body with a minimum turning radius: Dubins curves (forward only)
and Reeds-Shepp curves (forward and reverse), shared by the object planner and CL-CBS."""
