"""Hardware in the loop: the bridge (the planner FMU against the rig's interface) and the rig emulator."""
