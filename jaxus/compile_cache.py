"""JAX's persistent compilation cache for the ``jaxus`` commands and the benchmarks (a thin shell).

XLA executables are written to a directory and reused by the next process that compiles the same
program, so a second ``jaxus study`` with the same shapes skips the XLA compile (it still traces
and lowers the program, which is where a warm start's seconds go).

    from jaxus import compile_cache
    compile_cache.enable()              # $JAXUS_COMPILE_CACHE, else $XDG_CACHE_HOME/jaxus/xla,
                                        # else ~/.cache/jaxus/xla
    compile_cache.enable("/tmp/xla")    # an explicit directory
    compile_cache.stats()               # {"hits": ..., "misses": ...} in this process
    call, how = compile_cache.exported(fn, args, key="study-rbf-...")   # see below

What the cache key holds (JAX computes it): the lowered program (StableHLO, so every shape, dtype
and static setting baked into it: a static config that changes the computation changes the
program), the compile options, the XLA flags, the backend and the jax/jaxlib versions. Traced
values (data, keys, network weights passed as arguments) are not in it, and need not be. A
setting that does not change the program cannot change the result, so it cannot hide a change.

``JAXUS_COMPILE_CACHE=off`` (or ``0``, ``none``, empty) disables it, as does ``--no-compile-cache``.

A warm start still traces and lowers the program in Python, and for the study's closed loop (MJX,
ResNet and U-Net inside the BO scan) that is most of it: 56 of 70 s on the 2-core CPU.
:func:`exported` removes that too. The first run stores the lowered program as a serialised
``jax.export.Exported`` in ``DIR/exported/``; a later run with the same key deserialises it and
jits ``Exported.call``, whose lowering is the stored module, so XLA's persistent cache then hits as
well. Its key must name everything static the program depends on: it is the caller's ``key`` (e.g.
the study's config hash) plus a hash of the jaxus source files, the versions of jax, jaxlib, flax,
optax and mujoco-mjx, the backend and its devices, and the shapes/dtypes/tree of the arguments. So
an edited source file, another version, a changed config or a changed shape exports anew.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

__all__ = ["ENV", "default_dir", "enable", "disable", "stats", "resolve", "exported", "source_hash"]

ENV = "JAXUS_COMPILE_CACHE"
_OFF = ("", "0", "off", "none", "false", "no")

_counts = {"hits": 0, "misses": 0}
_lock = threading.Lock()
_listening = False
_dir: Path | None = None  # the enabled directory (None: off)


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

    global _dir
    d = resolve(path)
    if d is None:
        disable()
        return None
    d.mkdir(parents=True, exist_ok=True)
    _dir = d
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _listen()
    _reset_jax_cache()
    return d


def disable() -> None:
    """Turn the persistent compilation cache off (in-memory jit caches are unaffected)."""
    import jax

    global _dir
    _dir = None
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


# ----------------------------------------------------------------------------------------------
# exported programs: a warm start without tracing


def source_hash() -> str:
    """SHA-256 of every ``.py`` file of the jaxus package (path and content)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    from importlib import metadata

    out = []
    for name in ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx"):
        try:
            out.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            out.append(f"{name}=-")
    return ",".join(out)


def _node_types(treedef, acc: dict) -> list:
    """``[(node class, its auxiliary data)]`` of every node type in ``treedef`` (first seen)."""
    data = treedef.node_data()
    if data is not None:
        acc.setdefault(data[0], data[1])
    for child in treedef.children():
        _node_types(child, acc)
    return list(acc.items())


_registered: set[str] = set()


def _register(types) -> list[str] | None:
    """Register the pytree node classes of an exported program's trees for serialisation (named
    tuples by their fields; nodes without auxiliary data, such as flax.struct dataclasses of
    arrays, as empty). Returns their ``module:qualname`` names, or None if a node cannot be
    serialised (then the program is not cached)."""
    from jax import export

    names = []
    for cls, aux in types:
        if cls in (tuple, list, dict, type(None)):
            continue
        if not isinstance(cls, type):
            return None
        name = f"{cls.__module__}:{cls.__qualname__}"
        namedtuple = issubclass(cls, tuple) and hasattr(cls, "_fields")
        if not namedtuple and aux not in ((), None):
            return None
        if name not in _registered:
            if namedtuple:
                export.register_namedtuple_serialization(cls, serialized_name=name)
            else:
                export.register_pytree_node_serialization(
                    cls, serialized_name=name, serialize_auxdata=lambda aux: b"",
                    deserialize_auxdata=lambda b, aux=aux: aux)
            _registered.add(name)
        names.append(name)
    return sorted(set(names))


def _import_and_register(names: list[str]) -> None:
    import importlib

    types = []
    for name in names:
        mod, qual = name.split(":")
        obj = importlib.import_module(mod)
        for part in qual.split("."):
            obj = getattr(obj, part)
        namedtuple = issubclass(obj, tuple) and hasattr(obj, "_fields")
        types.append((obj, None if namedtuple else ()))
    _register(types)


def _program_key(key: str, args) -> str:
    import jax

    leaves, treedef = jax.tree.flatten(args)
    avals = [(tuple(getattr(a, "shape", ())), str(getattr(a, "dtype", type(a).__name__)),
              str(getattr(a, "sharding", ""))) for a in leaves]
    parts = [key, source_hash(), _versions(), jax.default_backend(),
             ",".join(sorted({d.device_kind for d in jax.devices()})), str(len(jax.devices())),
             str(treedef), repr(avals)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]


def exported(fn, args: tuple, key: str, directory: str | os.PathLike | None = None):
    """``(call, how)``: a function to ``jax.jit`` in place of ``fn`` for these ``args``, and
    ``how`` = "hit" (the program deserialised from the cache: no tracing), "miss" (exported now
    and stored) or "off" (no cache directory, or a tree that cannot be serialised: ``call`` is
    ``fn``).

    ``key`` must name every static setting ``fn`` closes over (configs, model architectures) that
    the arguments' shapes do not show; the rest of the key is added here (see the module
    docstring). ``directory``: default the enabled persistent-cache directory + ``/exported``.
    """
    import jax
    from jax import export

    base = Path(directory) if directory is not None else (
        _dir / "exported" if _dir is not None else None)
    if base is None:
        return fn, "off"
    name = _program_key(key, args)
    blob_file, meta_file = base / f"{name}.bin", base / f"{name}.json"
    if blob_file.is_file() and meta_file.is_file():
        try:
            meta = json.loads(meta_file.read_text())
            _import_and_register(meta["pytree_types"])
            exp = export.deserialize(bytearray(blob_file.read_bytes()))
            return exp.call, "hit"
        except Exception:  # noqa: BLE001 - a corrupt or foreign entry: export anew
            pass
    in_names = _register(_node_types(jax.tree.structure(args), {}))
    if in_names is None:
        return fn, "off"
    try:
        exp = export.export(jax.jit(fn))(*args)
    except Exception:  # noqa: BLE001 - e.g. a custom call export refuses: plain jit, no caching
        return fn, "off"
    out_names = _register(_node_types(exp.out_tree, {}))
    if out_names is None:
        return exp.call, "off"
    try:
        blob = exp.serialize()
    except (ValueError, ImportError):  # an unserialisable node, or no flatbuffers: no caching
        return exp.call, "off"
    base.mkdir(parents=True, exist_ok=True)
    tmp = blob_file.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(blob)
    os.replace(tmp, blob_file)
    names = sorted(set(in_names) | set(out_names))
    meta_file.write_text(json.dumps({"key": key, "pytree_types": names}))
    return exp.call, "miss"
