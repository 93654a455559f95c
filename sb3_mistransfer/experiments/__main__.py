"""``python -m sb3_mistransfer.experiments``: run, plot and report the paper's scenarios (see :mod:`.cli`)."""

import sys

from sb3_mistransfer.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
