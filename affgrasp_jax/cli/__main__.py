"""``python -m affgrasp_jax.cli``: the same as the ``affgrasp`` command."""

import sys

from affgrasp_jax.cli import main

sys.exit(main())
