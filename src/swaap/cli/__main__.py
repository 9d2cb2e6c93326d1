"""``python -m swaap.cli``."""

import sys

from swaap.cli import main

sys.exit(main())
