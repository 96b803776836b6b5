"""`python -m platform.pipeline pipelines/<x>.yaml`: see platform/pipeline/cli.py."""

import sys

from platform.pipeline.cli import main

sys.exit(main())
