"""Moved (#15): the model interface is `resad_jax.model.interface.PlannerModel`, its ResAD
implementation `resad_jax.model.resad.ResADModel` and the factory
`resad_jax.model.factory.default_model`. The old names import from here, with a DeprecationWarning,
for one release.
"""

from __future__ import annotations

import importlib
import warnings

_MOVED = {"default_model": "resad_jax.model.factory", "ResADModel": "resad_jax.model.resad"}


def __getattr__(name):
    """The moved names, from their new modules with a DeprecationWarning (PEP 562)."""
    if name in _MOVED:
        warnings.warn(f"{__name__}.{name} moved to {_MOVED[name]}.{name}; this alias goes away in the next release",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
