"""The shipped sweep files (TOML; docs/sweeps.md), package data: no Python here."""
