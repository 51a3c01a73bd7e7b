"""``python -m mosar ...`` (and ``torchrun --nproc-per-node P -m mosar train ...``)."""

import sys

from mosar.cli import main

sys.exit(main())
