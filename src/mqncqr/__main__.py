import sys

from mqncqr.cli import main

sys.exit(main())
