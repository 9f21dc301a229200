"""``python -m steer_torchrl``: the ``steer-torchrl`` command, for when the script is not on PATH."""

import sys

from steer_torchrl.cli import main

if __name__ == "__main__":
    sys.exit(main())
