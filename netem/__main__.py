"""``python -m teleop_lab.netem``: same as ``teleop netem``."""

import sys

from teleop_lab.netem.service import main

sys.exit(main())
