"""``python -m topopt_gran.cli``."""
import sys

from topopt_gran.cli.app import main

sys.exit(main())
