import sys

from snapseg.cli import main

sys.exit(main())
