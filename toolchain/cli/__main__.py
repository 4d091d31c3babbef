"""`python -m toolchain.cli`: the `sddt` command."""

import sys

from toolchain.cli import main

sys.exit(main())
