"""What a run leaves: the step records and summary, the run folder and its run.mcap, figures, report, replay."""
