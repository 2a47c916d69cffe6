"""`python -m resad_jax.data verify --data-root R --split S` (see resad_jax/data/verify.py)."""

import sys

from resad_jax.data.verify import main

if __name__ == "__main__":
    sys.exit(main())
