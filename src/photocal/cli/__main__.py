"""``python -m photocal.cli``."""

import sys

from . import main

sys.exit(main())
