import sys

from teleop_lab.master_app.service import main

sys.exit(main())
