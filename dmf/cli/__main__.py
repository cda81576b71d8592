"""`python -m dmf.cli`, the same as the `dmf` console script."""
import sys

from dmf.cli import main

sys.exit(main())
