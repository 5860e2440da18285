import sys

from teleop_lab.slave_app.service import main

sys.exit(main())
