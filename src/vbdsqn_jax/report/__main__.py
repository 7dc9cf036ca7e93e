"""python -m vbdsqn_jax.report RUN_DIR: regenerate a run directory's report."""

import sys

from vbdsqn_jax.report import main

sys.exit(main())
