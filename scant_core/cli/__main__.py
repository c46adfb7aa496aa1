"""``python -m scant_core.cli``: the ``scant`` command."""

import sys

from . import main

sys.exit(main())
