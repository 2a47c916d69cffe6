"""Old names of pdm modules that still import for one release (#15): the PEP 562 `__getattr__` of
`pdm.scene` and `pdm.metrics_v2`, whose names moved within pdm or to `resad_jax.geometry`.

pdm's copy of `resad_jax.deprecation.forwarder` (the same warning), because pdm imports nothing of the
project but geometry.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Callable, Mapping


def forwarder(module: str, moved: Mapping[str, tuple[str, str]]) -> Callable[[str], object]:
    """A module-level `__getattr__` for `module` (pass `__name__`) that returns a moved name from its new
    home with a DeprecationWarning "<module>.<name> moved to <new module>.<new name>".

    Args:
      moved: {old name: (new module, new name)}.
    Other names raise AttributeError, as for any module. The new module is imported only when a moved
    name is asked for (it may import `module`: `pdm.score` imports `pdm.metrics_v2`).
    """
    moved = dict(moved)

    def __getattr__(name: str):
        if name not in moved:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        new_module, new_name = moved[name]
        warnings.warn(f"{module}.{name} moved to {new_module}.{new_name}; this alias goes away in the next release",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(new_module), new_name)

    return __getattr__
