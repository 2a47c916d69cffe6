"""Moved (#15): the model interface is `resad_jax.model.interface.PlannerModel`, its ResAD
implementation `resad_jax.model.resad.ResADModel` and the factory
`resad_jax.model.factory.default_model`. The old names import from here, with a DeprecationWarning,
for one release.
"""

from __future__ import annotations

from resad_jax import deprecation

_MOVED = {"default_model": "resad_jax.model.factory", "ResADModel": "resad_jax.model.resad"}


__getattr__ = deprecation.forwarder(__name__, _MOVED)
