"""``python -m lmms.cli``: the ``lmms`` command."""

import sys

from lmms.cli import main

if __name__ == "__main__":  # not when a spawned worker process imports it as __mp_main__
    sys.exit(main())
