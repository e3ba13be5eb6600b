"""`python -m server.cli`: the `vmc` console script."""

import sys

from server.cli.main import main

sys.exit(main())
