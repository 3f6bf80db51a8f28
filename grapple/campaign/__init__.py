"""Campaigns: sweeps run on local processes or Dask, their tables and figures, the envelope."""
