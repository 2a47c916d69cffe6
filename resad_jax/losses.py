"""Moved to `resad_jax.training.losses` (the training package, #15).

This module only forwards the old names there (every name of the new module) with a DeprecationWarning,
for one release. It imports nothing of the new module until a name is asked for.
"""

from resad_jax import deprecation

__getattr__ = deprecation.forwarder(__name__, everything_from="resad_jax.training.losses")
