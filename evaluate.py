"""Evaluate a checkpoint: `python evaluate.py --checkpoint runs/tiny --out results/tiny [--k-sweep 1,2,4,8]`.

Thin entry point over `resad_jax.evaluation.main` (see its module docstring for the outputs).
"""

import sys

if __name__ == "__main__":
    from resad_jax.evaluation import main

    sys.exit(main())
