"""The shipped scenario files (TOML; docs/scenarios.md), package data: no Python here."""
