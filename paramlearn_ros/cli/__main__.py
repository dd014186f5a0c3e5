"""``python -m paramlearn_ros.cli``: the ``paramlearn`` command."""

import sys

from .main import main

sys.exit(main())
