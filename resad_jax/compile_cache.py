"""JAX's persistent compilation cache (on by default for training and evaluation) and compile-time
accounting.

`enable(config)` points `jax_compilation_cache_dir` at, in this order: $RESAD_COMPILE_CACHE (set it
to "" / "off" to disable), a cache folder the user already configured (JAX_COMPILATION_CACHE_DIR or
jax.config), else `<cache root>/jax_compile`, the cache root being the one of the scoring cache
(data.cache_dir, else $RESAD_CACHE_DIR, else ~/.cache/resad_jax; resad_jax.data.scoring). So a
second run of the same config (or a resumed one) loads its programs from disk instead of compiling
them. JAX keys each entry by the program, the JAX / XLA version, the flags and the device, so a
stale entry is never used; programs that compile in under a second are not stored
(jax_persistent_cache_min_compile_time_secs). JAX reads the folder once per process (the first
compilation after `enable`).

`CompileTimer` sums the trace, lowering and backend-compile (or cache-load) durations JAX reports
(`jax.monitoring`); `with timer.measure() as t: ...; t.seconds` gives what one region paid.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

import jax

from resad_jax.data.scoring import default_cache_root

ENV = "RESAD_COMPILE_CACHE"
_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
           "/jax/core/compile/backend_compile_duration")
_OFF = ("", "0", "off", "none", "false")


def cache_dir(config=None) -> Path | None:
    """The folder `enable` would use (None: disabled)."""
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env)
    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    return default_cache_root(config) / "jax_compile"


def enable(config=None) -> Path | None:
    """Turns on the persistent compilation cache (see the module docstring); returns its folder."""
    path = cache_dir(config)
    if path is None:
        return None
    path.mkdir(parents=True, exist_ok=True)
    if jax.config.jax_compilation_cache_dir != str(path):
        jax.config.update("jax_compilation_cache_dir", str(path))
    return path


class _Span:
    seconds = 0.0


class CompileTimer:
    """Accumulates JAX's compile-duration events of this process (thread-safe, process-wide)."""

    _lock = threading.Lock()
    _total = 0.0
    _registered = False

    def __init__(self):
        with CompileTimer._lock:
            if not CompileTimer._registered:
                jax.monitoring.register_event_duration_secs_listener(CompileTimer._listen)
                CompileTimer._registered = True

    @staticmethod
    def _listen(event, duration, **_):
        if event in _EVENTS:
            with CompileTimer._lock:
                CompileTimer._total += float(duration)

    @property
    def total(self) -> float:
        return CompileTimer._total

    @contextlib.contextmanager
    def measure(self):
        span = _Span()
        t0 = self.total
        try:
            yield span
        finally:
            span.seconds = self.total - t0
