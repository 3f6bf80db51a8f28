"""FMUs as Grapple drives them: loading the planner FMU, its inputs and outputs, plant FMUs, the compiled pair loop."""
