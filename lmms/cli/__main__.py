"""``python -m lmms.cli``: the ``lmms`` command."""

import sys

from lmms.cli import main

sys.exit(main())
