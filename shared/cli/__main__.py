"""``python -m shared.cli``: the ``teleop`` console script."""

import sys

from shared.cli import main

sys.exit(main())
