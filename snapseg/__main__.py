import sys

from snapseg.app.cli import main

sys.exit(main())
