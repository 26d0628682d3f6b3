"""`python -m relayjax.study`: see `relayjax.study` for the stages, budgets and bundles."""

import sys

from relayjax.study.cli import main

sys.exit(main())
