import sys

from mwov_hil.cli.main import main

sys.exit(main())
