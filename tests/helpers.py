"""Shared test helpers: dtype-aware tolerances (as in tinygp's test utilities)."""

import numpy as np


def assert_allclose(actual, desired, rtol=None, atol=None, dtype=None):
    actual = np.asarray(actual)
    dtype = np.dtype(dtype or actual.dtype)
    if rtol is None:
        rtol = 1e-4 if dtype == np.float32 else 1e-8
    if atol is None:
        atol = 1e-4 if dtype == np.float32 else 1e-8
    np.testing.assert_allclose(actual, np.asarray(desired), rtol=rtol, atol=atol)
