import sys

from atomlib.cli import main

sys.exit(main())
