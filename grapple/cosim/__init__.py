"""The co-simulation master: the planner FMU against a plant, stepped in Python or in the compiled pair loop."""
