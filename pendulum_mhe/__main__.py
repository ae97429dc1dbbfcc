"""``python -m pendulum_mhe``: the ``pendulum-mhe`` command line."""

import sys

from mhe.cli import main

if __name__ == "__main__":
    sys.exit(main())
