"""``python -m ptl_agents.cli``: the ``ptl`` command."""

import sys

from ptl_agents.cli import main

if __name__ == "__main__":
    sys.exit(main())
