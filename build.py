"""Build the Grapple FMUs into dist/: `python build.py --help`. The builder is fmu_build/builder.py
(also `python -m fmu_build`, and `grapple build` once installed); --cross-check then writes the FMI
cross-check package (grapple/export/cross_check.py)."""

import sys

from fmu_build.builder import main
from grapple.export.cross_check import package_command

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:], package_command))
