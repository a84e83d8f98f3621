"""A study's run axis sharded over devices with ``jax.sharding``: one 1-D mesh named "runs".

Runs of a study are independent (each is a function of its own PRNG key and of arguments every
run shares: phantoms, estimator variables, φ_D parameters), so the run axis splits over devices
with no communication at all: device d computes the runs of its block, exactly the one-device
program at a smaller batch. This module builds that split:

    mesh = run_mesh()                                   # all of jax.devices(), axis "runs"
    fn = shard_runs(study, mesh, in_axes=(2, None, None, None), out_axis=2)   # jitted
    args, runs = prepare((keys, phantoms, variables, dk_params), (2, None, None, None), mesh)
    trace = cut_runs(to_host(fn(*args)), out_axis=2, runs=runs)

``in_axes[i]`` is the run axis of every leaf of positional argument i, or None for an argument
every device gets whole (replicated). Every leaf of the output has its run axis at ``out_axis``.

Why ``shard_map`` and not only ``jit`` with ``in_shardings``: the closed loop
(``jaxus.study.loop``) reshapes (F, P, R) to (P, F·R) and (F, P·R) on the way into the
simulator and the GP; with R sharded, the merged axis is no longer a contiguous block per
device, and the SPMD partitioner inserts all-gathers (31 in the tests' tiny closed loop on 4 CPU
devices, measured with ``compiled.as_text()``), i.e. moves every run to every device.
``shard_map`` states the truth instead: each device runs the function on its own block.

Padding. The per-device block must be the same size, so R runs are padded to
``padded_size(R, n) = n·ceil(R / n)`` by repeating run 0 along the run axis of every run-axis
argument (its key, in the closed loop: the padded runs recompute run 0 and are cut off). The real
runs keep their own keys, so their results do not depend on the padding: runs never mix (no
reduction, sort or normalisation crosses the run axis), which ``tests/test_sharding.py`` checks
by changing the padding's keys and finding the real runs bit for bit unchanged. What padding and
device count do change is the batch each device compiles for: XLA fuses and vectorises the
program for (R / n) runs differently than for R, which moves float32 results by rounding (the
design poses are exact; see docs/study.md, "Sharding over devices").

Several hosts: call ``jax.distributed.initialize()`` first (one process per host); then
``jax.devices()`` lists every host's devices, ``run_mesh()`` spans them all, :func:`prepare`
builds global arrays from values every process computes the same (from the same seed), and
:func:`to_host` gathers the sharded result onto every process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["RUNS", "run_mesh", "run_spec", "run_sharding", "replicated", "padded_size",
           "pad_runs", "cut_runs", "shard_runs", "prepare", "to_host"]

RUNS = "runs"


def run_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"runs"``: over ``jax.devices()`` (every process's devices after
    ``jax.distributed.initialize``), its first ``devices`` entries when an int, or the given
    devices."""
    all_devices = jax.devices()
    if devices is None:
        devices = all_devices
    elif isinstance(devices, int):
        if not 1 <= devices <= len(all_devices):
            raise ValueError(f"devices={devices}: need 1 <= devices <= {len(all_devices)} "
                             f"(the devices JAX sees: {len(all_devices)} x "
                             f"{all_devices[0].platform})")
        devices = all_devices[:devices]
    return Mesh(np.array(list(devices)), (RUNS,))


def run_spec(axis: int | None) -> PartitionSpec:
    """``PartitionSpec`` splitting dimension ``axis`` over "runs" (None: replicated)."""
    return PartitionSpec() if axis is None else PartitionSpec(*([None] * axis), RUNS)


def run_sharding(mesh: Mesh, axis: int) -> NamedSharding:
    """``NamedSharding`` of an array whose run axis is dimension ``axis``."""
    return NamedSharding(mesh, run_spec(axis))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def padded_size(runs: int, n_devices: int) -> int:
    """The smallest multiple of ``n_devices`` that is >= ``runs``."""
    if runs < 1 or n_devices < 1:
        raise ValueError(f"need runs >= 1 and n_devices >= 1, got {runs}, {n_devices}")
    return -(-runs // n_devices) * n_devices


def _run_size(args, in_axes) -> int:
    sizes = {(i, a.shape[ax]) for i, (x, ax) in enumerate(zip(args, in_axes, strict=True))
             if ax is not None for a in jax.tree.leaves(x)}
    if not sizes:
        raise ValueError("in_axes marks no argument with a run axis (all None)")
    if len({s for _, s in sizes}) != 1:
        raise ValueError(f"the run-axis arguments disagree on the number of runs: "
                         f"{sorted(sizes)} (argument index, size)")
    return sizes.pop()[1]


def pad_runs(x, axis: int, size: int):
    """Every leaf of ``x`` extended along ``axis`` to ``size`` by repeating index 0 there."""

    def pad(a):
        n = a.shape[axis]
        if n > size:
            raise ValueError(f"cannot pad {n} runs down to {size}")
        if n == size:
            return a
        xp = np if isinstance(a, np.ndarray) else jnp
        return xp.concatenate([a, xp.repeat(xp.take(a, xp.arange(1), axis=axis), size - n,
                                            axis=axis)], axis=axis)

    return jax.tree.map(pad, x)


def cut_runs(tree, out_axis: int, runs: int):
    """The first ``runs`` entries along ``out_axis`` of every leaf (the padding cut off)."""
    return jax.tree.map(lambda a: a[(slice(None),) * out_axis + (slice(0, runs),)], tree)


def shard_runs(fn: Callable, mesh: Mesh, in_axes: Sequence[int | None], out_axis: int,
               **jit_kwargs):
    """``jax.jit`` of ``fn`` with the run axis split over ``mesh``'s "runs" axis.

    Args:
      fn: pure function of positional arguments; runs must not interact (see the module doc).
      mesh: from :func:`run_mesh`.
      in_axes: per positional argument, the run axis of its leaves or None (replicated).
      out_axis: the run axis of every output leaf.
      jit_kwargs: passed to ``jax.jit`` (e.g. ``compiler_options``).

    Returns:
      The jitted function (``.trace(...).lower().compile()`` as for any ``jax.jit``); the run
      axis of its arguments must be a multiple of the mesh size (:func:`prepare` pads), and its
      outputs are sharded over the mesh along ``out_axis``.
    """
    in_axes = tuple(in_axes)
    # check_vma=False: the body has no collectives, and the check's bookkeeping would have to
    # thread through every scan/cond/while of the BO program for nothing
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=tuple(run_spec(a) for a in in_axes),
                           out_specs=run_spec(out_axis), check_vma=False)
    # the same shardings on the jit: numpy / one-device inputs are placed by the call (JAX
    # refuses a run axis that is not a multiple of the mesh size, naming the argument)
    return jax.jit(mapped, in_shardings=tuple(NamedSharding(mesh, run_spec(a)) for a in in_axes),
                   out_shardings=run_sharding(mesh, out_axis), **jit_kwargs)


def prepare(args: Sequence, in_axes: Sequence[int | None], mesh: Mesh):
    """``(placed args, runs)``: the run-axis arguments padded to a multiple of the mesh size
    (:func:`pad_runs`) and every argument made a global ``jax.Array`` on the mesh — run-axis
    leaves split along their axis, the rest replicated.

    ``jax.make_array_from_callback`` builds each process's own shards from the full value, so on
    several hosts every process passes the same values (derive them from the same seed)."""
    in_axes = tuple(in_axes)
    runs = _run_size(args, in_axes)
    size = padded_size(runs, mesh.devices.size)

    def place(x, axis):
        if axis is not None:
            x = pad_runs(x, axis, size)
        sharding = NamedSharding(mesh, run_spec(axis))

        def put(a):
            a = np.asarray(a)
            return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

        return jax.tree.map(put, x)

    return tuple(place(x, a) for x, a in zip(args, in_axes, strict=True)), runs


def to_host(tree):
    """NumPy copies of a (sharded) result; gathered from every process where this process holds
    only its own shards (several hosts)."""

    def get(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a)

    return jax.tree.map(get, tree)
