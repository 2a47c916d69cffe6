"""Deprecated: `NavsimSource` moved to `resad_jax.data.source` (this re-export goes away in the next release)."""

import warnings

from resad_jax.data.source import NavsimSource, _TrainIterator, stage_needs_scoring  # noqa: F401

warnings.warn("resad_jax.data_source moved to resad_jax.data.source; import NavsimSource from there",
              DeprecationWarning, stacklevel=2)
