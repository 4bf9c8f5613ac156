"""``python -m peelnet`` is the ``peelnet`` command."""

import sys

from .cli import main

sys.exit(main())
