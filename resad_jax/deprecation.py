"""Old names that still import for one release (#15): one PEP 562 `__getattr__` factory for every module
whose names moved. (`resad_jax.pdm.deprecation` is pdm's copy, for `pdm.scene` and `pdm.metrics_v2`: pdm
imports nothing of the project but geometry.)"""

from __future__ import annotations

import importlib
import warnings
from typing import Callable, Mapping


def forwarder(module: str, moved: Mapping[str, str | tuple[str, str]] | None = None, *,
              everything_from: str | None = None,
              outside: Mapping[str, tuple[str, Callable[[], object]]] | None = None) -> Callable[[str], object]:
    """A module-level `__getattr__` for `module` (pass `__name__`) that returns a moved name from its new
    home with a DeprecationWarning "<module>.<name> moved to <new module>.<new name>".

    Args:
      moved: {old name: new module, or (new module, new name) when the name changed too}.
      everything_from: forward every other non-dunder name this module has (a module that moved whole).
      outside: {old name: (where it went, in words; a function returning the object that holds it now)}
        for a name that left the package (the warning says "moved to <where>").
    Names found in none raise AttributeError, as for any module. The new module is imported only
    when a moved name is asked for.
    """
    moved, outside = dict(moved or {}), dict(outside or {})

    def __getattr__(name: str):
        if name in outside:
            where, holder = outside[name]
            warnings.warn(f"{module}.{name} moved to {where}; this alias goes away in the next release",
                          DeprecationWarning, stacklevel=2)
            return getattr(holder(), name)
        target = None
        if name in moved:
            new = moved[name]
            target = new if isinstance(new, tuple) else (new, name)
        elif everything_from and not name.startswith("__") and hasattr(importlib.import_module(everything_from), name):
            target = (everything_from, name)
        if target is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        warnings.warn(f"{module}.{name} moved to {target[0]}.{target[1]}; this alias goes away in the next release",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(target[0]), target[1])

    return __getattr__
