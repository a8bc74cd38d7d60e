"""``python -m diffenv_cli``: the same as the ``diffenv`` console script."""

import sys

from diffenv_cli.main import main

sys.exit(main())
