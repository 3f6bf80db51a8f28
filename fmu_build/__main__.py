import sys

from fmu_build.builder import main

sys.exit(main())
