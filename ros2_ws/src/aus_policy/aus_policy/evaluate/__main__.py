"""`python -m aus_policy.evaluate`: the aus-eval command."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
