"""`python -m focus_rs` runs the `focus-rs` command line."""

import sys

from focus_rs.cli import main

sys.exit(main())
