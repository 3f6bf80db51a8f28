"""The `grapple` command: build the FMUs, validate and run scenarios, run the paper's experiments,
campaigns, rehearse rig days. One module per command family (`main.py` dispatches to them)."""
