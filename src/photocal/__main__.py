"""``python -m photocal``: the same as the ``photocal`` command."""

import sys

from .cli import main

sys.exit(main())
