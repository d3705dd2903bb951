"""``python -m services.cli``: the ``carpush`` command."""

import sys

from services.cli import main

sys.exit(main())
