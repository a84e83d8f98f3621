"""Compile timing for the benchmarks: trace / lower / XLA compile split, the persistent cache,
and a cold-then-warm driver that reruns a benchmark in two fresh processes on one new cache
directory (so the warm number is what a user's second run waits, not an in-process jit cache).

    from coldwarm import add_cache_args, setup_cache, timed_compile, cold_warm
    add_cache_args(parser)            # --compile-cache DIR, --no-compile-cache, --cold-warm
    setup_cache(args)                 # before the first compile
    compiled, t = timed_compile(fn, *args)   # t = {"trace_s", "lower_s", "compile_s", "total_s",
                                             #      "cache_hits", "cache_misses"}
    if args.cold_warm: return cold_warm(__file__, argv)   # prints both rows side by side
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import jax

MARK = "COLDWARM_JSON "

# A --cold-warm driver only starts the two measured processes, but the benchmarks' imports create
# arrays (jaxus.phantom.PHANTOMS), which on a GPU would make the driver preallocate 75 % of the
# device memory and leave the measured process too little (seen on an H100: the cold compile's
# autotuner ran out of memory). So the driver's own JAX runs on the CPU (a config update, not the
# environment: the measured processes inherit the caller's platform setting).
if "--cold-warm" in sys.argv:
    jax.config.update("jax_platforms", "cpu")  # jax may be imported already; no backend is up yet


def add_cache_args(ap, cold_warm: bool = True) -> None:
    ap.add_argument("--compile-cache", metavar="DIR", default=None,
                    help="persistent XLA cache directory (default: $JAXUS_COMPILE_CACHE, else "
                         "~/.cache/jaxus/xla)")
    ap.add_argument("--no-compile-cache", action="store_true", help="compile from scratch")
    if not cold_warm:
        return
    ap.add_argument("--cold-warm", action="store_true",
                    help="run this benchmark twice in fresh processes on a new empty cache "
                         "directory and print cold compile, warm start and run time side by side")


def setup_cache(args) -> str | None:
    """Enable the persistent cache per the flags; prints and returns its directory (or None)."""
    if args.no_compile_cache:
        print("# persistent compilation cache: off", flush=True)
        return None
    from jaxus import compile_cache  # not imported with --no-compile-cache (older checkouts)

    d = compile_cache.enable(args.compile_cache)
    print(f"# persistent compilation cache: {d} (a rerun with the same shapes loads the compiled "
          "programs; --no-compile-cache for cold compiles)", flush=True)
    return None if d is None else str(d)


def _cache_counts() -> dict:
    try:
        from jaxus import compile_cache
    except ImportError:
        return {"hits": 0, "misses": 0}
    return compile_cache.stats()


def timed_compile(fn, *args, compiler_options=None):
    """``jax.jit(fn)`` traced, lowered and compiled for ``args``; returns (compiled, seconds of
    each phase, persistent-cache hits/misses of this compile, StableHLO size in characters)."""
    before = _cache_counts()
    t0 = time.perf_counter()
    traced = jax.jit(fn).trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile(compiler_options) if compiler_options else lowered.compile()
    t3 = time.perf_counter()
    after = _cache_counts()
    return compiled, {
        "trace_s": round(t1 - t0, 2), "lower_s": round(t2 - t1, 2),
        "compile_s": round(t3 - t2, 2), "total_s": round(t3 - t0, 2),
        "cache_hits": after["hits"] - before["hits"],
        "cache_misses": after["misses"] - before["misses"],
        "stablehlo_chars": len(lowered.as_text()),
    }


def emit(result: dict) -> None:
    """Print the machine-readable line :func:`cold_warm` reads back."""
    print(MARK + json.dumps(result), flush=True)


def cold_warm(script: str, argv: list[str], cache_dir: str | None = None) -> dict:
    """Run ``script argv`` twice, each in a fresh process, on one new (or the given) cache
    directory: returns ``{"cold": result, "warm": result}`` (each the script's :func:`emit`)."""
    argv = [a for a in argv if a != "--cold-warm"]
    d = cache_dir or tempfile.mkdtemp(prefix="jaxus-xla-")
    out = {"cache_dir": d}
    for phase in ("cold", "warm"):
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, script, *argv, "--compile-cache", d],
                           capture_output=True, text=True, env=os.environ.copy())
        sys.stdout.write(p.stdout)
        if p.returncode:
            sys.stderr.write(p.stderr[-4000:])
            raise SystemExit(f"{phase} run failed (rc {p.returncode})")
        lines = [ln[len(MARK):] for ln in p.stdout.splitlines() if ln.startswith(MARK)]
        out[phase] = json.loads(lines[-1])
        out[phase]["process_wall_s"] = round(time.perf_counter() - t0, 1)
    return out
