"""``python -m fastev``: the fastev command line (what torchrun's ``-m fastev`` starts)."""

import sys

from .cli import main

sys.exit(main())
