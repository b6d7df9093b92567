"""``python -m motionrefit_addon ...``: the command line (see :mod:`motionrefit_addon.cli`)."""
import sys

from .cli import run

if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
