"""Grapple's runs and FMUs for other tools: SSP packages, the FMI cross-check package, CAN logs."""
