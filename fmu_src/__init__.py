"""The FMUs' hand-written C (the instance and the FMI 2.0 / 3.0 wrappers), package data for the
builder (fmu_build/): no Python here."""
