"""`python -m tracker.cli`: the same as the `any6d` command."""
import sys

from tracker.cli import main

sys.exit(main())
