"""`python -m grapple.cli`."""

import sys

from grapple.cli.main import main

sys.exit(main())
