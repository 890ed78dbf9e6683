"""``python -m myarm_hil``: the same commands as ``myarm-hil``."""

import sys

from myarm_hil.cli import main

sys.exit(main())
