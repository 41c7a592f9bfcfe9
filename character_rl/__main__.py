"""``python -m character_rl``: the ``character-rl`` command."""

import sys

from character_rl.cli import main

if __name__ == "__main__":  # imported, not run (a documentation tool, say): nothing to do
    sys.exit(main())
