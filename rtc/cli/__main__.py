"""``python -m rtc.cli``: the same entry point as the ``rtc`` script."""

import sys

from rtc.cli import main

sys.exit(main())
