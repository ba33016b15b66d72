"""``python -m torchrl_dqbs.train.report``."""

import sys

from torchrl_dqbs.train.report.cli import main

sys.exit(main())
