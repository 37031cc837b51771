"""``python -m hpga_fast.profile ...``: see :mod:`hpga_fast.profile.cli`."""

from hpga_fast.profile.cli import main

raise SystemExit(main())
