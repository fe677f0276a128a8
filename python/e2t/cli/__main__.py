"""`python -m e2t.cli`: the `e2t` command."""

import sys

from e2t.cli import main

sys.exit(main())
