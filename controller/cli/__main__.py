"""`python -m controller.cli …` is `hammer …`."""

import sys

from controller.cli import main

sys.exit(main())
