import sys

from hpga_fast.experiment.cli import main

sys.exit(main())
