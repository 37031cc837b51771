"""``python -m hpga_fast.train`` (and ``torchrun ... -m hpga_fast.train``)."""

import sys

from hpga_fast.train.cli import main

sys.exit(main())
