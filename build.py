"""Build the Grapple FMUs into dist/: `python build.py --help`. The builder is fmu_build/builder.py
(also `python -m fmu_build`, and `grapple build` once installed)."""

import sys

from fmu_build.builder import main

if __name__ == "__main__":
    sys.exit(main())
