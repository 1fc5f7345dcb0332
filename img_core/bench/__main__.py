"""``python -m img_core.bench``: the paper's experiments (see :mod:`img_core.bench.run`)."""

import sys

from img_core.bench.run import main

sys.exit(main())
