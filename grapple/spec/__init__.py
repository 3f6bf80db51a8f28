"""What a run is asked to be: scenario and sweep files (their schemas), and the operator's stop."""
