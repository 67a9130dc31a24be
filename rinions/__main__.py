"""``python -m rinions`` runs the ``rinions`` command."""

import sys

from rinions.cli import main

if __name__ == "__main__":
    sys.exit(main())
