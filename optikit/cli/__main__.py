import sys

from optikit.cli import main

sys.exit(main())
