"""Moved to `resad_jax.data.synthetic.sim` (the traffic simulation and the ego expert, #15).

This module only forwards the old names there (every name of the new module) with a DeprecationWarning,
for one release. It imports nothing of the new module until a name is asked for.
"""

import importlib
import warnings

_MOVED_TO = "resad_jax.data.synthetic.sim"


def __getattr__(name):
    """`name` from `resad_jax.data.synthetic.sim`, with a DeprecationWarning (PEP 562)."""
    if not name.startswith("__"):
        module = importlib.import_module(_MOVED_TO)
        if hasattr(module, name):
            warnings.warn(f"{__name__}.{name} moved to {_MOVED_TO}.{name}; this alias goes away in the next "
                          f"release", DeprecationWarning, stacklevel=2)
            return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
