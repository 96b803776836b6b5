"""`python -m platform.sweep sweeps/<x>.yaml`: see platform/sweep/cli.py."""

import sys

from platform.sweep.cli import main

sys.exit(main())
