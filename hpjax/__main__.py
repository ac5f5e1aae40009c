"""``python -m hpjax``: the ``hpjax`` command (see :mod:`hpjax.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
