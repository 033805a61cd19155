import sys

from plant_emulator.cli import main

sys.exit(main())
