"""JAX's persistent compilation cache for the ``jaxus`` commands and the benchmarks (a thin shell).

XLA executables are written to a directory and reused by the next process that compiles the same
program, so a second ``jaxus study`` with the same shapes skips the XLA compile (it still traces
and lowers the program, which is where a warm start's seconds go).

    from jaxus import compile_cache
    compile_cache.enable()              # $JAXUS_COMPILE_CACHE, else $XDG_CACHE_HOME/jaxus/xla,
                                        # else ~/.cache/jaxus/xla
    compile_cache.enable("/tmp/xla")    # an explicit directory
    compile_cache.stats()               # {"hits": ..., "misses": ...} in this process

What the cache key holds (JAX computes it): the lowered program (StableHLO, so every shape, dtype
and static setting baked into it: a static config that changes the computation changes the
program), the compile options, the XLA flags, the backend and the jax/jaxlib versions. Traced
values (data, keys, network weights passed as arguments) are not in it, and need not be. A
setting that does not change the program cannot change the result, so it cannot hide a change.

``JAXUS_COMPILE_CACHE=off`` (or ``0``, ``none``, empty) disables it, as does ``--no-compile-cache``.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

__all__ = ["ENV", "default_dir", "enable", "disable", "stats", "resolve"]

ENV = "JAXUS_COMPILE_CACHE"
_OFF = ("", "0", "off", "none", "false", "no")

_counts = {"hits": 0, "misses": 0}
_lock = threading.Lock()
_listening = False


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/jaxus/xla``, or ``~/.cache/jaxus/xla`` without ``XDG_CACHE_HOME``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxus" / "xla"


def resolve(path: str | os.PathLike | None = None) -> Path | None:
    """The directory to use: ``path`` if given, else ``$JAXUS_COMPILE_CACHE`` if set (``off``
    → ``None``), else :func:`default_dir`."""
    if path is not None:
        return Path(path).expanduser()
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    return default_dir()


def _on_event(name: str, **_) -> None:
    if name == "/jax/compilation_cache/cache_hits":
        with _lock:
            _counts["hits"] += 1
    elif name == "/jax/compilation_cache/cache_misses":
        with _lock:
            _counts["misses"] += 1


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent compilation cache on in ``resolve(path)`` (created if missing); returns
    the directory, or ``None`` when ``$JAXUS_COMPILE_CACHE`` says off.

    Every program is cached, however small or fast to compile (JAX's defaults skip programs that
    compile in under 1 s, i.e. most of a CPU study's small ones). Call before the first compile;
    later calls switch the directory.
    """
    import jax

    d = resolve(path)
    if d is None:
        disable()
        return None
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _listen()
    _reset_jax_cache()
    return d


def disable() -> None:
    """Turn the persistent compilation cache off (in-memory jit caches are unaffected)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", None)
    _reset_jax_cache()


def _reset_jax_cache() -> None:
    # JAX initialises its cache object once, at the first compile; a directory set later is only
    # picked up after a reset (private API: skipped if it moves)
    try:
        from jax._src import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass


def _listen() -> None:
    global _listening
    with _lock:
        if _listening:
            return
        _listening = True
    import jax

    jax.monitoring.register_event_listener(_on_event)


def stats() -> dict:
    """Persistent-cache ``{"hits", "misses"}`` counted in this process since the first call of
    :func:`enable` or :func:`stats` (JAX's monitoring events; each compile that consults the
    cache is one hit or one miss)."""
    _listen()
    with _lock:
        return dict(_counts)
