import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
# tests that run `jaxus ...` commands must not write into the user's XLA cache (~/.cache/jaxus/xla);
# tests/test_compile_cache.py points the cache at a temporary directory itself
os.environ.setdefault("JAXUS_COMPILE_CACHE", "off")
