"""``python -m mfcx.cli``: the ``mfcx`` command."""

import sys

from . import main

if __name__ == "__main__":
    sys.exit(main())
