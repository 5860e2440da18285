"""``python -m teleop_lab.shared.cli``: the ``teleop`` console script."""

import sys

from teleop_lab.shared.cli import main

sys.exit(main())
