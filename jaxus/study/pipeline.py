"""The study as cached stages: dataset → iqe → dkdata → dk → bo → report.

Each stage writes into ``OUT/<stage>-<hash>/`` where the hash covers the stage's own settings and
the hashes of the stages it reads; ``config.json`` (those settings) is written first and
``DONE`` (timing) last. A stage whose ``DONE`` exists is skipped, so a rerun of an interrupted
study resumes at the first unfinished stage, and changing a setting recomputes only the stages
that depend on it. Inside the unfinished stage only ``*-checkpoint`` entries survive the restart:
the IQE stage checkpoints every epoch, so an interrupted 100-epoch training resumes at its last
finished epoch. This module is the thin shell (files, progress bars, clocks) around the pure
core in ``jaxus.study.loop`` / ``jaxus.study.report``.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import platform
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxus.study.config import StudyConfig, config_hash

__all__ = ["STAGES", "STAGE_FIELDS", "stage_dirs", "run_study", "scan_config", "bo_config"]

STAGES = ("dataset", "iqe", "dkdata", "dk", "bo", "report")
# the StudyConfig fields each stage depends on (besides its upstream stages)
STAGE_FIELDS = {
    "dataset": ("seed", "image_size", "settle", "settle_iterations", "physics_steps", "timestep",
                "n_images", "val_fraction", "dataset_phantoms", "write_png"),
    "iqe": ("seed", "classifier", "unet", "channels", "iqe_epochs", "iqe_batch", "classifier_train",
            "unet_train"),
    "dkdata": ("seed", "dk_phantoms", "dk_per_phantom", "qc_expectation", "settle",
               "settle_iterations", "physics_steps", "timestep", "image_size"),
    "dk": ("seed", "dk_hidden", "dk_max_epochs", "dk_patience", "feedbacks"),
    "bo": ("seed", "phantoms", "feedbacks", "methods", "runs", "n_steps", "n_init", "n_candidates",
           "n_starts", "ascent_steps", "xi", "qc_expectation", "settle", "settle_iterations",
           "physics_steps", "timestep", "image_size"),
    "report": ("preset",),
}
UPSTREAM = {"dataset": (), "iqe": ("dataset",), "dkdata": ("iqe",), "dk": ("dkdata",),
            "bo": ("iqe", "dk"), "report": ("bo", "dkdata", "dk")}
_SEED_OFFSET = {s: i for i, s in enumerate(STAGES)}
# entries of an unfinished stage directory that survive a restart: a stage that writes them (the
# IQE training checkpoints, one per epoch) resumes from them instead of starting over
RESUMABLE_SUFFIX = "-checkpoint"
SCAN_BATCH = 256  # fixed batch of the dataset / DK-data scans (one compile, reused)
# each method's BO runs are cached on their own (OUT/bo-methods/<method>-<hash>/), so a study that
# adds a method to a finished one runs only the new method
METHOD_CACHE = "bo-methods"


def n_devices(devices=None) -> int:
    """How many devices the BO runs are sharded over (``devices``: None = all, or N)."""
    return jax.device_count() if devices is None else int(devices)


def _rounding_settings(config: StudyConfig, n_dev: int) -> dict:
    """The BO runs' settings that change their numbers only by float32 rounding (which BO
    amplifies): hashed where set, left out at their defaults so that those hashes stay as before."""
    d = {"devices": n_dev} if n_dev > 1 else {}
    d.update({k: getattr(config, k) for k in ("score_batch", "scan_batch") if getattr(config, k)})
    return d


def stage_dirs(config: StudyConfig, n_dev: int = 1) -> dict[str, tuple[str, dict]]:
    """``{stage: (dirname, stage config)}``; the hash chains through the upstream stages.

    ``n_dev``: the devices the BO runs are sharded over. Sharded runs agree with one device's only
    to float32 rounding (which BO amplifies), so with more than one device the count joins the
    BO stage's hash: a study never reuses runs computed on another number of devices. The same
    holds for a nonzero ``score_batch`` or ``scan_batch`` (the estimators' and the simulator's
    blocks; 0 keeps the hashes of before)."""
    full = config.to_dict()
    out: dict[str, tuple[str, dict]] = {}
    for s in STAGES:
        d = {k: full[k] for k in STAGE_FIELDS[s]}
        if s == "bo":
            d.update(_rounding_settings(config, n_dev))
        d["upstream"] = {u: out[u][0] for u in UPSTREAM[s]}
        if s == "dataset":  # a new simulated world invalidates every stage (all are downstream)
            from jaxus.phantom import SIMULATOR_VERSION

            d["simulator"] = SIMULATOR_VERSION
        out[s] = (f"{s}-{config_hash(d)}", d)
    return out


def scan_config(config: StudyConfig):
    from jaxus.phantom import ScanConfig

    return ScanConfig(image_size=(config.image_size, config.image_size), settle=config.settle,
                      settle_iterations=config.settle_iterations,
                      physics_steps=config.physics_steps, timestep=config.timestep)


def bo_config(config: StudyConfig):
    from jaxus import bo

    return bo.BOConfig(n_steps=config.n_steps, n_init=config.n_init,
                       n_candidates=config.n_candidates, n_starts=config.n_starts,
                       ascent_steps=config.ascent_steps, xi=config.xi)


def _key(config: StudyConfig, stage: str):
    return jax.random.fold_in(jax.random.PRNGKey(config.seed), _SEED_OFFSET[stage])


# The libraries whose version can change a study's numbers for the same config and seed (the
# simulator, the networks, the optimisers); recorded with every stage.
_VERSIONED = ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "opencv-python-headless")


def _versions() -> dict:
    found = {}
    for name in _VERSIONED:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def _cpu() -> str | None:
    """The host CPU's model name: XLA compiles CPU code for the host's instruction set, so float32
    rounding (and a BO trace, which amplifies it) can differ between CPU models."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or None
    model = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in info if ln.startswith("flags")), [])
    isa = [f for f in ("avx512f", "avx2", "fma") if f in flags]  # what XLA's CPU code may use
    return f"{model} [{' '.join(isa)}]"


def _machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
            "processes": jax.process_count(), "cpu": _cpu(), "versions": _versions()}


# ----------------------------------------------------------------------------------------------
# stages: fn(config, dir, inputs: {upstream stage: its dir}, log) -> None, writing into dir


def stage_dataset(config: StudyConfig, d: Path, inputs: dict, log: Callable) -> None:
    """Balanced simulated dataset in memory (``dataset.npz``); PNG layout too when cv2 exists."""
    from tqdm import tqdm

    from jaxus.phantom.dataset import assign_splits, sample_balanced

    bar = tqdm(total=config.n_images, desc="dataset", unit="img")

    def progress(b, counts, quota):
        bar.n = int(np.minimum(counts, quota).sum())
        bar.refresh()

    # small images: screen at the final size in render batches of the screening size, so the
    # whole stage (and the DK-data stage) uses ONE compiled scan program (compiles are slow on CPU)
    small = config.image_size <= 64
    extra = dict(screen_size=config.image_size, batch=SCAN_BATCH, render_batch=SCAN_BATCH) \
        if small else {}
    records = sample_balanced(_key(config, "dataset"), config.n_images, config.dataset_phantoms,
                              scan_config(config), progress=progress, **extra)
    bar.close()
    n_val = round(config.n_images * config.val_fraction)
    grades = np.array([r.grade for r in records], np.int32)
    split = assign_splits(grades, n_val, config.seed).astype(str)
    np.savez_compressed(
        d / "dataset.npz",
        images=np.stack([r.image for r in records]),
        masks=(np.stack([r.mask for r in records]) > 127).astype(np.uint8),
        grades=grades, split=split,
        quality=np.array([r.quality for r in records], np.float32),
        force=np.array([r.force for r in records], np.float32),
        poses=np.stack([r.pose for r in records]).astype(np.float32),
        phantom=np.array([r.phantom for r in records]),
    )
    if config.write_png:
        try:
            import cv2  # noqa: F401
        except ImportError:
            log("dataset: OpenCV missing; PNG dataset skipped (dataset.npz has everything)")
        else:
            from jaxus.phantom.dataset import write_dataset

            write_dataset(str(d / "png"), records, n_val=n_val, seed=config.seed)


def _load_dataset(d: Path):
    from jaxus.iqe_flax.data import Arrays

    z = np.load(d / "dataset.npz")
    ids = np.array([f"{i:06d}" for i in range(len(z["grades"]))])
    return Arrays(z["images"], z["grades"], z["masks"], ids, z["split"]), z


def _iqe_overrides(config: StudyConfig, kind: str) -> dict:
    from jaxus.iqe_flax.transforms import InputConfig

    inp = (InputConfig(size=config.image_size) if config.channels == 3 else
           InputConfig(size=config.image_size, channels=1, mean=(0.449,), std=(0.226,)))
    over = dict(config.unet if kind == "unet" else config.classifier)
    over = {k: tuple(v) if isinstance(v, list) else v for k, v in over.items()}
    return {**over, "input": inp}


def iqe_train_config(config: StudyConfig, kind: str):
    """The ``TrainConfig`` of the study's ``kind`` estimator ("classifier-ssop" | "unet"): the
    recipe's defaults, then ``iqe_epochs``/``iqe_batch``, then the per-network overrides
    (``classifier_train`` | ``unet_train``, which win: the paper preset's classifier trains at
    batch 64 beside the U-Net's 16)."""
    from jaxus.iqe_flax import train

    over = {"epochs": config.iqe_epochs, "batch_size": config.iqe_batch, "seed": config.seed,
            **dict(config.unet_train if kind == "unet" else config.classifier_train)}
    return train.default_train_config("unet" if kind == "unet" else kind, **over)


def stage_iqe(config: StudyConfig, d: Path, inputs: dict, log: Callable) -> None:
    """Train the q_c classifier (RN+SSoP) and the q_s U-Net on the dataset's train split."""
    from jaxus.iqe_flax import estimator, train

    arrays, _ = _load_dataset(inputs["dataset"])
    if np.any(arrays.split == "train"):
        arrays = arrays.subset(np.flatnonzero(arrays.split == "train"))
    for name, kind in (("qc", "classifier-ssop"), ("qs", "unet")):
        over = _iqe_overrides(config, kind)
        tcfg = iqe_train_config(config, kind)
        if kind == "unet":
            over["area_ref"] = train.reference_area(arrays.masks)
            targets = arrays.masks
        else:
            targets = arrays.grades
        cfg = estimator.default_config(kind, **over)
        model = estimator.build_model(kind, cfg)
        t0 = time.perf_counter()
        # a checkpoint per epoch: an interrupted stage resumes (run_study keeps *-checkpoint
        # entries until DONE is written)
        variables, hist = train.fit(model, arrays.images, targets, tcfg,
                                    ckpt_dir=d / f"{name}{RESUMABLE_SUFFIX}",
                                    desc=f"iqe {name} ({kind})")
        estimator.save_estimator(d / name, kind, cfg, variables,
                                 train_config=dataclasses.asdict(tcfg), history=hist,
                                 n_images=len(arrays), seconds=time.perf_counter() - t0)



def _load_iqes(d: Path):
    from jaxus.iqe_flax.estimator import load_estimator

    mc, vc, _ = load_estimator(d / "qc")
    ms, vs, _ = load_estimator(d / "qs")
    return mc, ms, {"qc": vc, "qs": vs}


def stage_dkdata(config: StudyConfig, d: Path, inputs: dict, log: Callable) -> None:
    """LHS poses on the DK phantoms (paper: 600 on P0 + 600 on P1), scanned and IQE-scored."""
    from tqdm import tqdm

    from jaxus import space
    from jaxus.iqe_flax.score import qc_apply, qc_with_force, qs_apply
    from jaxus.phantom import PHANTOMS, scan_batch

    mc, ms, variables = _load_iqes(inputs["iqe"])
    sc = scan_config(config)

    @jax.jit
    def score(variables, images, force, f_min):
        qc = jax.vmap(lambda im: qc_apply(mc, variables["qc"], im, config.qc_expectation))(images)
        qs = jax.vmap(lambda im: qs_apply(ms, variables["qs"], im))(images)
        return qc_with_force(qc, force, f_min), qc_with_force(qs, force, f_min)

    key = _key(config, "dkdata")
    out = {k: [] for k in ("poses", "phantom", "qc", "qs", "gt", "grade")}
    n = config.dk_per_phantom
    n_blocks = -(-n // SCAN_BATCH)
    bar = tqdm(total=n * len(config.dk_phantoms), desc="dkdata", unit="pose")
    for i, name in enumerate(config.dk_phantoms):
        ph = PHANTOMS[name]
        poses = np.asarray(space.latin_hypercube(jax.random.fold_in(key, i), n))
        padded = np.concatenate([poses, np.repeat(poses[:1], n_blocks * SCAN_BATCH - n, 0)])
        res = {k: [] for k in ("qc", "qs", "gt", "grade")}
        for b in range(n_blocks):  # fixed (SCAN_BATCH, 6) blocks: the dataset stage's program
            s = scan_batch(ph, jnp.asarray(padded[b * SCAN_BATCH:(b + 1) * SCAN_BATCH]), sc)
            qc, qs = score(variables, s.image, s.force, ph.min_force)
            for k, v in (("qc", qc), ("qs", qs), ("gt", s.quality), ("grade", s.grade)):
                res[k].append(np.asarray(v))
            bar.update(min(SCAN_BATCH, n - b * SCAN_BATCH))
        out["poses"].append(poses)
        out["phantom"].append(np.full(n, name))
        for k, v in res.items():
            out[k].append(np.concatenate(v)[:n])
    bar.close()
    np.savez(d / "dkdata.npz", **{k: np.concatenate(v) for k, v in out.items()})


def stage_dk(config: StudyConfig, d: Path, inputs: dict, log: Callable) -> None:
    """One φ_D per feedback, trained on that feedback's IQE scores of the DK data."""
    from tqdm import tqdm

    from jaxus import deep_kernel

    z = np.load(inputs["dkdata"] / "dkdata.npz")
    tcfg = deep_kernel.TrainConfig(hidden=tuple(config.dk_hidden), max_epochs=config.dk_max_epochs,
                                   patience=config.dk_patience)
    curves = {}
    for i, fb in enumerate(tqdm(config.feedbacks, desc="dk", unit="feedback")):
        res = deep_kernel.train(jax.random.fold_in(_key(config, "dk"), i), z["poses"], z[fb], tcfg)
        deep_kernel.save(d / f"dk_{fb}.msgpack", res.params,
                         {"feedback": fb, "best_epoch": res.best_epoch,
                          "stopped_epoch": res.stopped_epoch,
                          "best_val_mse": float(res.val_loss[res.best_epoch])})
        curves[f"{fb}_train"] = res.train_loss
        curves[f"{fb}_val"] = res.val_loss
        curves[f"{fb}_best_epoch"] = np.array(res.best_epoch)
        curves[f"{fb}_stopped_epoch"] = np.array(res.stopped_epoch)
    np.savez(d / "curves.npz", **curves)


_CACHE_WORDS = {"hit": "warm start: cached XLA executable", "miss": "cold: compiled and cached",
                "off": "cold: persistent cache off"}


def _cache_outcome(before: dict, after: dict) -> str:
    """"hit" / "miss" of the persistent compilation cache between two ``compile_cache.stats()``,
    "off" when it was not consulted (``--no-compile-cache``)."""
    if after["hits"] > before["hits"]:
        return "hit"
    return "miss" if after["misses"] > before["misses"] else "off"


def method_dir(config: StudyConfig, out: Path, inputs: dict, method: str, n_dev: int = 1) -> Path:
    """``OUT/bo-methods/<method>-<hash>``: one method's runs, keyed by the BO stage's settings
    without the method list, the upstream stages, the method and (if > 1) the device count."""
    full = config.to_dict()
    d = {k: full[k] for k in STAGE_FIELDS["bo"] if k != "methods"}
    d.update(_rounding_settings(config, n_dev))
    d["upstream"] = {u: Path(inputs[u]).name for u in UPSTREAM["bo"]}
    d["method"] = method
    return Path(out) / METHOD_CACHE / f"{method}-{config_hash(d)}"


_TRACE_FIELDS = ("poses", "q", "best_so_far", "gt", "gt_grade", "n_nonfinite", "n_ei_fallbacks",
                 "n_degenerate_fits")


EVALUATE = "evaluate"  # the shared program's name beside the methods' in compile_ahead


def _lower_part(fn, args, in_axes, mesh, key: str):
    """Shard ``fn``'s run axis over ``mesh`` (axis 2 of every output), trace and lower it for
    ``args`` (arrays or ``jax.ShapeDtypeStruct``): ``(lowered, how, out)`` with ``how`` the
    exported-program outcome ("hit" | "miss" | "off", :func:`jaxus.compile_cache.exported`
    under ``key``; "" = off, as with several processes: the exported-program cache is
    single-process only) and ``out`` the outputs as ``ShapeDtypeStruct``s placed as the program
    places them (the next part's arguments)."""
    from jaxus import compile_cache, sharding

    if jax.process_count() > 1:
        key = ""
    base = sharding.shard_runs(fn, mesh, in_axes, out_axis=2)
    call, how = compile_cache.exported(base, args, key=key) if key else (base, "off")
    try:
        traced = jax.jit(call).trace(*args)
    except Exception:  # noqa: BLE001 - a stored program that does not fit these arguments
        if how == "off":
            raise
        how = "off"
        traced = jax.jit(base).trace(*args)
    placed = sharding.run_sharding(mesh, 2)
    out = jax.tree.map(lambda o: jax.ShapeDtypeStruct(o.shape, o.dtype, sharding=placed),
                       traced.out_info)
    return traced.lower(), how, out


def _how(outcomes: list[str]) -> str:
    """One exported-program outcome for several programs: "miss" if any was exported now, "hit"
    if all were loaded, "partly" if some were loaded and the rest not exportable, else "off"."""
    if "miss" in outcomes:
        return "miss"
    return "hit" if set(outcomes) == {"hit"} else "partly" if "hit" in outcomes else "off"


def _place_inputs(variables, dk_params, phantoms, keys, devices=None):
    """``(mesh, (keys, phantoms, variables, dk_params) placed on it)``: the run axis R of the keys
    split over ``devices`` (``jaxus.sharding.run_mesh``), padded to a multiple of their number."""
    from jaxus import sharding

    mesh = sharding.run_mesh(devices)
    args, _ = sharding.prepare((keys, phantoms, variables, dk_params), (2, None, None, None), mesh)
    return mesh, args


def _method_dk(method: str, dk_params):
    """φ_D's parameters for a Deep Kernel method; None for the others (their programs take none)."""
    from jaxus import bo

    return dk_params if method in bo.DEEP_KERNELS else None


def _lower_evaluate(config: StudyConfig, models, mesh, placed, cache_key: str = "",
                    scan_fn=None) -> dict:
    """Trace and lower the closed loop's evaluate program (MJX scan, estimators, force gate; see
    ``jaxus.study.loop.make_evaluate``), shared by every method: a dict with ``lowered``, ``how``,
    ``out`` (its outputs, abstract) and ``trace_lower_s``. ``scan_fn``: the simulator (default
    ``jaxus.phantom.scan``; tests pass a cheap stand-in)."""
    from jaxus import sharding
    from jaxus.phantom import scan
    from jaxus.study.loop import RUN_AXES, make_evaluate

    scan_fn = scan if scan_fn is None else scan_fn
    mc, ms = models
    keys, phantoms, variables, _ = placed
    F, P, R = keys.shape[:3]
    bc = bo_config(config)
    poses = jax.ShapeDtypeStruct((F, P, R, bc.box.dim), jnp.dtype(bc.dtype),
                                 sharding=sharding.run_sharding(mesh, 2))
    fn = make_evaluate(scan_config(config), mc, ms, config.qc_expectation, scan_fn,
                       feedbacks=config.feedbacks, with_ground_truth=True, dtype=bc.dtype,
                       score_batch=config.score_batch, scan_batch=config.scan_batch)
    t0 = time.perf_counter()
    lowered, how, out = _lower_part(fn, (poses, phantoms, variables), RUN_AXES.evaluate, mesh,
                                    f"study-eval:{cache_key}" if cache_key else "")
    return {"lowered": lowered, "how": how, "out": out, "mesh": mesh,
            "trace_lower_s": time.perf_counter() - t0}


def _lower_method(config: StudyConfig, method: str, models, mesh, placed, evaluated,
                  cache_key: str = "", scan_fn=None) -> dict:
    """Trace and lower one method's programs of the host-driven closed loop (``init``,
    ``acquire``, ``update``, ``finish`` of ``jaxus.study.loop.make_loop_parts``; the shared
    evaluate program is :func:`_lower_evaluate`'s, whose abstract outputs are ``evaluated``): a
    dict with ``lowered`` ({part: Lowered}), ``how`` and ``trace_lower_s``. ``scan_fn``: as
    for :func:`_lower_evaluate` (the method's parts do not call it)."""
    from jaxus.phantom import scan
    from jaxus.study.loop import RUN_AXES, make_loop_parts

    mc, ms = models
    keys, _, _, dk = placed
    dk = _method_dk(method, dk)
    parts = make_loop_parts(scan_config(config), bo_config(config), method, mc, ms,
                            config.qc_expectation, scan if scan_fn is None else scan_fn,
                            feedbacks=config.feedbacks, with_ground_truth=True)
    t0 = time.perf_counter()
    lowered, hows = {}, []

    def lower(part, args):
        low, how, out = _lower_part(getattr(parts, part), args, getattr(RUN_AXES, part), mesh,
                                    f"study-bo:{cache_key}:{part}" if cache_key else "")
        lowered[part] = low
        hows.append(how)
        return out

    states, design, _ = lower("init", (keys, dk))
    pose, fitted = lower("acquire", (states, dk))
    q, truth = evaluated
    lower("update", (states, pose, q, dk))
    n_init, n_steps = config.n_init, config.n_steps
    lower("finish", (states, design, [q] * n_init, [pose] * n_steps, [q] * n_steps,
                     [fitted.params] * n_steps, [truth] * (n_init + n_steps), dk))
    return {"lowered": lowered, "how": _how(hows), "trace_lower_s": time.perf_counter() - t0}


def _compile_lowered(prep: dict) -> dict:
    """``prep`` of :func:`_lower_method` / :func:`_lower_evaluate` with ``compiled`` (one
    executable, or a dict of them) and ``xla_compile_s`` added (XLA releases the GIL while it
    compiles, so this may run on a worker thread)."""
    t0 = time.perf_counter()
    low = prep["lowered"]
    compiled = {k: v.compile() for k, v in low.items()} if isinstance(low, dict) else low.compile()
    t1 = time.perf_counter()
    return {**prep, "compiled": compiled, "xla_compile_s": t1 - t0, "compiled_at": t1}


def compile_ahead(lower: Callable[[str], dict], names: list[str], workers: int) -> dict:
    """``{name: future of _compile_lowered(lower(name))}``: each program is traced in turn on
    this thread (Python holds the GIL) while the ones before it compile on up to ``workers``
    threads, so on a CPU the BO stage's XLA compiles overlap each other and the tracing. The
    executables are those of a sequential compile (same HLO, same compiler)."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="jaxus-compile")
    try:
        return {n: pool.submit(_compile_lowered, lower(n)) for n in names}
    finally:
        pool.shutdown(wait=False)  # the futures finish; no new work


def _run_method(config: StudyConfig, method: str, placed, evaluate: dict, log: Callable,
                runs: int, program: Callable[[], dict],
                cache_before: dict | None = None) -> tuple[dict, dict]:
    """One method's closed-loop runs and the ground truth of every pose (the simulator's label
    of each evaluated image, from the evaluate program): ``({field: (F, P, R, ...) array},
    timing)``.

    ``placed``: :func:`_place_inputs`'s arguments (the run axis padded to a multiple of the
    devices; the padding is cut off here, leaving ``runs``). ``evaluate``: the compiled shared
    program (:func:`_compile_lowered` of :func:`_lower_evaluate`). ``program``: returns this
    method's compiled parts (:func:`compile_ahead`'s future's ``result``, or a compile here).
    ``cache_before``: ``compile_cache.stats()`` before the programs compiled ahead (their cache
    counters overlap; the outcome is then the stage's so far: "hit" means at least one hit).
    The loop is ``jaxus.study.loop.run_parts``: the n_init + n_steps evaluations driven from
    Python, each part one executable, so the simulator and estimators are compiled once per
    study. ``timing``'s compile fields are this method's four programs (the evaluate program has
    its own entry in the stage's timing.json)."""
    from jaxus import compile_cache, sharding
    from jaxus.study.loop import LoopParts, run_parts

    keys, phantoms, variables, dk = placed
    dk = _method_dk(method, dk)
    F, P = keys.shape[:2]
    hits = compile_cache.stats()
    t_wait = time.perf_counter()
    prep = program()
    wait_s = time.perf_counter() - t_wait
    c = prep["compiled"]
    parts = LoopParts(init=c["init"], acquire=c["acquire"], evaluate=evaluate["compiled"],
                      update=c["update"], finish=c["finish"])
    t2 = time.perf_counter()
    tr, (gq, gg) = jax.block_until_ready(run_parts(parts, config.n_init + config.n_steps, keys,
                                                   phantoms, variables, dk))
    t3 = time.perf_counter()
    tr, gq, gg = sharding.cut_runs(sharding.to_host((tr, gq, gg)), 2, runs)
    n_dev = evaluate["mesh"].devices.size
    cache = _cache_outcome(cache_before if prep.get("ahead") and cache_before else hits,
                           compile_cache.stats())
    how = prep["how"]
    exp_words = {"hit": "programs loaded, not traced", "miss": "programs exported",
                 "partly": "programs partly loaded", "off": "not exported"}[how]
    compile_s = prep["trace_lower_s"] + prep["xla_compile_s"]
    ahead = f"; compiled ahead, waited {wait_s:.1f} s" if prep.get("ahead") else ""
    log(f"bo {method}: compile {compile_s:.1f} s (trace+lower {prep['trace_lower_s']:.1f} s, "
        f"{exp_words}; XLA {prep['xla_compile_s']:.1f} s, {_CACHE_WORDS[cache]}{ahead}), "
        f"{F * P * runs} runs × {config.n_steps} steps in {t3 - t2:.1f} s"
        + (f" on {n_dev} devices" if n_dev > 1 else ""))
    poses = np.asarray(tr.poses)  # (F, P, R, T, 6)
    out = {"poses": poses, "q": np.asarray(tr.qualities), "best_so_far": np.asarray(tr.best_so_far),
           "gt": np.asarray(gq), "gt_grade": np.asarray(gg),
           "n_nonfinite": np.asarray(tr.n_nonfinite), "n_ei_fallbacks": np.asarray(tr.n_ei_fallbacks),
           "n_degenerate_fits": np.asarray(tr.n_degenerate_fits)}
    timing = {"compile_s": compile_s, "trace_lower_s": prep["trace_lower_s"],
              "xla_compile_s": prep["xla_compile_s"], "compile_cache": cache,
              "exported_program": how, "run_s": t3 - t2, "runs": F * P * runs, "devices": n_dev,
              "padded_runs": F * P * keys.shape[2]}
    if prep.get("ahead"):
        timing["compile_wait_s"] = wait_s
    return out, timing


def stage_bo(config: StudyConfig, d: Path, inputs: dict, log: Callable, devices=None,
             compile_threads: int | None = None) -> None:
    """All BO runs, vmapped over feedbacks × phantoms × runs and sharded over ``devices``
    (default all; see :func:`_run_method`): one evaluate program (simulator + estimators) shared
    by every method and each method's own four small programs (``jaxus.study.loop.LoopParts``);
    each method's runs cached in :func:`method_dir` (reused by any study with the same
    settings). With several processes every process runs this stage (the runs are split over all
    of their devices) and process 0 writes the files.

    ``compile_threads``: on a CPU (default: as many as it has cores) the programs are traced in
    turn and compiled on that many threads ahead of their runs (:func:`compile_ahead`); on an
    accelerator (default 1) each compiles just before it runs."""
    from tqdm import tqdm

    from jaxus import bo, compile_cache, deep_kernel
    from jaxus.phantom import PHANTOMS, stack_phantoms

    mc, ms, variables = _load_iqes(inputs["iqe"])
    dk_params = None
    if set(config.methods) & set(bo.DEEP_KERNELS):
        dks = [deep_kernel.load(inputs["dk"] / f"dk_{fb}.msgpack") for fb in config.feedbacks]
        dk_params = jax.tree.map(lambda *a: jnp.stack(a), *dks)
    phantoms = stack_phantoms([PHANTOMS[p] for p in config.phantoms])
    F, P, R = len(config.feedbacks), len(config.phantoms), config.runs
    # common random numbers: the same run keys (so the same initial design) for every method
    keys = jax.random.split(_key(config, "bo"), F * P * R).reshape(F, P, R, -1)
    results, timing = {}, {}
    writer = jax.process_index() == 0
    dirs = {m: method_dir(config, d.parent, inputs, m, n_devices(devices)) for m in config.methods}
    # the evaluate program's exported-program key: the BO stage's settings without the methods
    # (the hash of a method directory with "method" = "evaluate")
    evaluate_key = method_dir(config, d.parent, inputs, EVALUATE, n_devices(devices)).name
    todo = [m for m in config.methods if not (dirs[m] / "DONE").is_file()]
    dev_kw = {} if devices is None else {"devices": devices}

    mesh = placed = None
    if todo:
        mesh, placed = _place_inputs(variables, dk_params, phantoms, keys, **dev_kw)
    lowered_evaluate = {}

    def lower(name):
        if name == EVALUATE:
            lowered_evaluate.update(_lower_evaluate(config, (mc, ms), mesh, placed,
                                                    cache_key=evaluate_key))
            return lowered_evaluate
        return _lower_method(config, name, (mc, ms), mesh, placed, lowered_evaluate["out"],
                             cache_key=dirs[name].name)

    if compile_threads is None:  # XLA:CPU compiles on one thread: overlap them on a CPU
        compile_threads = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    names = [EVALUATE] + todo if todo else []  # evaluate first: the methods' lowering needs it
    cache_before = compile_cache.stats()
    t_compile = time.perf_counter()
    ahead = (compile_ahead(lower, names, min(compile_threads, len(names)))
             if compile_threads > 1 and names else {})
    evaluate = None
    if todo:
        prep = ahead[EVALUATE].result() if ahead else _compile_lowered(lower(EVALUATE))
        evaluate = prep
        cache = _cache_outcome(cache_before, compile_cache.stats())
        timing[EVALUATE] = {"compile_s": prep["trace_lower_s"] + prep["xla_compile_s"],
                            "trace_lower_s": prep["trace_lower_s"],
                            "xla_compile_s": prep["xla_compile_s"], "compile_cache": cache,
                            "exported_program": prep["how"]}
        log(f"bo {EVALUATE} (simulator + estimators, one program for every method): compile "
            f"{timing[EVALUATE]['compile_s']:.1f} s (trace+lower {prep['trace_lower_s']:.1f} s, "
            f"XLA {prep['xla_compile_s']:.1f} s, {_CACHE_WORDS[cache]}"
            + ("; counted with the programs compiled beside it" if ahead else "") + ")")
    for method in tqdm(config.methods, desc="bo", unit="method", disable=not writer):
        md = dirs[method]
        if method not in todo:
            with np.load(md / "trace.npz") as z:
                results[method] = {k: z[k] for k in _TRACE_FIELDS}
            timing[method] = {**json.loads((md / "timing.json").read_text()), "cached": True}
            log(f"bo {method}: cached ({md})")
            continue
        if method in ahead:
            program = (lambda f: lambda: {**f.result(), "ahead": True})(ahead[method])
        else:
            program = (lambda m: lambda: _compile_lowered(lower(m)))(method)
        results[method], timing[method] = _run_method(config, method, placed, evaluate, log, R,
                                                      program, cache_before)
        if not writer:
            continue
        md.mkdir(parents=True, exist_ok=True)
        np.savez(md / "trace.npz", **results[method])
        (md / "timing.json").write_text(json.dumps(timing[method], indent=2))
        (md / "DONE").write_text(json.dumps({"machine": _machine()}))
    if not writer:
        return
    if ahead:  # what a user waits for the compiles, overlapped on threads
        done = [f.result() for f in ahead.values()]
        timing["compile_ahead"] = {"threads": min(compile_threads, len(names)),
                                   "programs": names,
                                   "sum_compile_s": sum(p["trace_lower_s"] + p["xla_compile_s"]
                                                        for p in done),
                                   "compile_wall_s": max(p["compiled_at"] for p in done) - t_compile}
        log(f"bo: {len(done)} programs compiled on {timing['compile_ahead']['threads']} threads "
            f"in {timing['compile_ahead']['compile_wall_s']:.1f} s of wall time (one after the "
            f"other: {timing['compile_ahead']['sum_compile_s']:.1f} s)")
    np.savez(d / "traces.npz", methods=np.array(config.methods),
             feedbacks=np.array(config.feedbacks), phantoms=np.array(config.phantoms),
             n_init=np.array(config.n_init),
             **{k: np.stack([results[m][k] for m in config.methods]) for k in _TRACE_FIELDS})
    (d / "timing.json").write_text(json.dumps(timing, indent=2))


def stage_report(config: StudyConfig, d: Path, inputs: dict, log: Callable) -> None:
    from jaxus.study.report import write_report

    write_report(d, config, inputs["bo"], inputs["dkdata"], inputs["dk"])


STAGE_FUNCS = {"dataset": stage_dataset, "iqe": stage_iqe, "dkdata": stage_dkdata, "dk": stage_dk,
               "bo": stage_bo, "report": stage_report}


def _remove(path: Path) -> None:
    shutil.rmtree(path) if path.is_dir() else path.unlink()


def _barrier(name: str) -> None:
    """Wait for every process (a no-op in a single process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"jaxus-study-{name}")


def run_study(out, config: StudyConfig, *, log: Callable = print, stages=None,
              devices=None, compile_threads: int | None = None) -> dict:
    """Run (or resume) the study under ``out``; returns ``{stage: {"dir", "seconds", "cached"}}``.

    ``stages`` (default :data:`STAGE_FUNCS`) maps stage names to functions, so tests can inject
    failures or counters. ``devices``: shard the BO runs over the first N devices (default: all
    of them); the run keys do not depend on it, but the float32 rounding does, so a count > 1 is
    part of the BO stage's hash (:func:`stage_dirs`; docs/study.md says what is equal).
    ``compile_threads``: see :func:`stage_bo` (the executables, so the numbers, are the same).

    Several processes (after ``jax.distributed.initialize``, ``out`` on a file system every
    process sees): process 0 computes and writes every stage but ``bo`` while the others wait at
    a barrier and then read its files; every process runs ``bo`` (the runs are split over all of
    their devices) and process 0 writes it.
    """
    stages = STAGE_FUNCS if stages is None else stages
    lead = jax.process_index() == 0
    out = Path(out)
    if lead:
        out.mkdir(parents=True, exist_ok=True)
        (out / "study_config.json").write_text(json.dumps(config.to_dict(), indent=2))
    dirs = stage_dirs(config, n_devices(devices))
    result = {}
    for s in STAGES:
        name, scfg = dirs[s]
        d = out / name
        done = d / "DONE"
        if not lead and s != "bo":  # process 0 computes it; read its result after the barrier
            _barrier(s)
            info = json.loads(done.read_text())
            result[s] = {"dir": str(d), "seconds": info["seconds"], "cached": True}
            continue
        if done.is_file():
            info = json.loads(done.read_text())
            result[s] = {"dir": str(d), "seconds": info["seconds"], "cached": True}
            log(f"[{s}] cached: {d} ({info['seconds']:.1f} s when computed)")
            _barrier(s)
            continue
        kept = []
        if lead:
            if d.exists():  # a half-written stage from an interrupted run: keep its checkpoints
                for p in d.iterdir():
                    if p.name.endswith(RESUMABLE_SUFFIX):
                        kept.append(p.name)
                    else:
                        _remove(p)
            d.mkdir(parents=True, exist_ok=True)
            (d / "config.json").write_text(json.dumps(
                {"stage": s, **scfg, "study": config.to_dict()}, indent=2, default=str))
        if s == "bo":  # every process runs it: start once process 0 has prepared its directory
            _barrier("bo-start")
        log(f"[{s}] running -> {d}" + (f" (resuming from {', '.join(sorted(kept))})" if kept else ""))
        t0 = time.perf_counter()
        inputs = {u: out / dirs[u][0] for u in UPSTREAM[s]}
        extra = {}
        if s == "bo":  # no results depend on these two (devices > 1 is in the stage's hash)
            extra = {k: v for k, v in (("devices", devices), ("compile_threads", compile_threads))
                     if v is not None}
        stages[s](config, d, inputs, log, **extra)
        sec = time.perf_counter() - t0
        if lead:
            done.write_text(json.dumps({"seconds": sec, "finished": time.strftime(
                "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": _machine()}))
            for p in d.glob(f"*{RESUMABLE_SUFFIX}"):  # resumable state is no longer needed
                _remove(p)
        _barrier(s)
        result[s] = {"dir": str(d), "seconds": sec, "cached": False}
        log(f"[{s}] done in {sec:.1f} s")
    if not lead:
        return result
    (out / "stages.json").write_text(json.dumps(result, indent=2))
    # the report's files are also copied to the top of OUT for convenience
    rep = Path(result["report"]["dir"])
    for f in rep.iterdir():
        if f.is_file() and f.name not in ("DONE", "config.json"):
            shutil.copy2(f, out / f.name)
    return result
