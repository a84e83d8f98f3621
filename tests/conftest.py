import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
# tests that run `jaxus ...` commands must not write into the user's XLA cache (~/.cache/jaxus/xla);
# tests/test_compile_cache.py points the cache at a temporary directory itself
os.environ.setdefault("JAXUS_COMPILE_CACHE", "off")

# The suite's time is mostly XLA:CPU compiling small programs once each (its runs are tiny), and
# LLVM's optimisation passes are most of a compile: at backend optimisation level 0 the same
# programs compile faster (docs/study.md; tests/test_bo.py side by side on the shared 2-core
# machine: 251 vs 388 CPU-s, 706 vs 1008 s wall). The tests check the same numbers against the same
# oracles; only the generated machine code is less optimised. Set here, before JAX starts its CPU
# backend, so the CLI and ROS-node subprocesses inherit it. JAXUS_TEST_XLA_OPT=default runs the
# suite with XLA's default optimisation instead.
_FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("JAXUS_TEST_XLA_OPT", "fast") != "default" and \
        "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_XLA).strip()
