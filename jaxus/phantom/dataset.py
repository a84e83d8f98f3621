"""The on-disk image-quality dataset that the IQE code reads (``jaxus simulate-dataset``).

Layout (agreed with the IQE side; do not change)::

    ROOT/
      manifest.csv   header: id,split,grade,quality,phantom,x,y,f_z,roll,pitch,yaw,force,
                             image,mask,polygon
      images/<grade>/<id>.png   8-bit grayscale H×W, class folders 1..5
      masks/<id>.png            8-bit, 0 or 255
      polygons/<id>.json        {"image": ..., "width": W, "height": H, "polygons": [[[x, y], ...]]}

Sampling (the paper's 2290 = 2061 train + 229 val images, balanced over the grades): poses come in
batches per phantom, half from a Latin hypercube over region A and half from a Gaussian around that
phantom's best screened pose (σ drawn from {0.08, 0.2, 0.35} of each range, clipped to A), because
grades 2-5 are rare under plain LHS. Each batch is screened at a small image size; only poses whose
grade still has quota are rendered at full size; a pose is kept if its full-size grade has quota.
The phantoms take turns, so every class holds images from every phantom. The split is stratified by
grade: ``round(n_val · count_c / n)`` (largest remainder) of each class go to ``val``, chosen by a
seeded permutation. Same seed → same dataset.

OpenCV is imported inside the I/O functions only (the GPU image has no OpenCV).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import space
from jaxus.phantom.phantoms import PHANTOMS, Phantom
from jaxus.phantom.scan import ScanConfig, scan_batch

__all__ = [
    "MANIFEST_FIELDS",
    "Record",
    "sample_balanced",
    "assign_splits",
    "write_dataset",
    "read_manifest",
    "mask_polygons",
    "contact_sheet",
    "grade_sheets",
]

MANIFEST_FIELDS = (
    "id",
    "split",
    "grade",
    "quality",
    "phantom",
    "x",
    "y",
    "f_z",
    "roll",
    "pitch",
    "yaw",
    "force",
    "image",
    "mask",
    "polygon",
)
NEAR_BEST_SIGMAS = (0.08, 0.2, 0.35)
_DEFAULT_CONFIG = ScanConfig()


class Record(NamedTuple):
    """One kept acquisition: image/mask (H, W) uint8, pose (6,), ground truth, phantom name."""

    phantom: str
    pose: np.ndarray
    grade: int
    quality: float
    force: float
    image: np.ndarray
    mask: np.ndarray


def _quotas(n: int, k: int = 5) -> np.ndarray:
    q = np.full(k, n // k)
    q[: n % k] += 1
    return q


def _candidates(key: jax.Array, n: int, best: np.ndarray | None) -> np.ndarray:
    k1, k2, k3 = jax.random.split(key, 3)
    lhs = np.asarray(space.latin_hypercube(k1, n))
    if best is None:
        return lhs
    width = space.REGION.width
    sig = np.asarray(NEAR_BEST_SIGMAS)[np.asarray(jax.random.randint(k2, (n // 2,), 0, 3))]
    near = best + np.asarray(jax.random.normal(k3, (n // 2, 6))) * sig[:, None] * width
    near = np.clip(near, space.REGION.low, space.REGION.high)
    return np.concatenate([lhs[: n - n // 2], near]).astype(np.float32)


def sample_balanced(
    key: jax.Array,
    n: int,
    phantoms: Sequence[str] = ("P0", "P1", "P2"),
    config: ScanConfig = _DEFAULT_CONFIG,
    *,
    screen_size: int = 32,
    batch: int = 256,
    render_batch: int = 32,
    max_batches: int = 400,
    progress=None,
) -> list[Record]:
    """Draw ``n`` acquisitions balanced over grades 1..5 and over ``phantoms``.

    The quota of each (phantom, grade) cell is ``n / (5 · n_phantoms)`` up to rounding. Batch
    shapes are fixed (``batch`` screened, ``render_batch`` rendered, padded), so nothing
    recompiles between batches.

    Raises:
      ValueError: on an unknown phantom name or ``n < 5``.
      RuntimeError: when ``max_batches`` batches do not fill the quotas.
    """
    unknown = [p for p in phantoms if p not in PHANTOMS]
    if unknown:
        raise ValueError(f"unknown phantom(s) {unknown}; choose from {sorted(PHANTOMS)}")
    if n < 5:
        raise ValueError(f"n must be >= 5 (one image per grade), got {n}")
    n_ph = len(phantoms)
    # quota[p, c]: split each grade's quota over the phantoms, rotating who gets the remainder.
    quota = np.zeros((n_ph, 5), dtype=int)
    for c, qc in enumerate(_quotas(n)):
        share = _quotas(int(qc), n_ph)
        quota[:, c] = np.roll(share, c)
    screen = dataclasses.replace(config, image_size=(screen_size, screen_size))
    best: list[np.ndarray | None] = [None] * n_ph
    records: list[Record] = []
    counts = np.zeros((n_ph, 5), dtype=int)
    for b in range(max_batches):
        if np.all(counts >= quota):
            break
        k = b % n_ph
        if np.all(counts[k] >= quota[k]):
            continue
        name = phantoms[k]
        ph: Phantom = PHANTOMS[name]
        key, sub = jax.random.split(key)
        poses = _candidates(sub, batch, best[k])
        coarse = scan_batch(ph, jnp.asarray(poses), screen)
        q = np.asarray(coarse.quality)
        if best[k] is None or q.max() > 0.8:
            best[k] = poses[int(np.argmax(q))]
        g = np.asarray(coarse.grade)
        keep, left = [], quota[k] - counts[k]
        for i in range(batch):  # only as many per grade as could still be used
            if left[g[i] - 1] > 0:
                keep.append(i)
                left[g[i] - 1] -= 1
        for start in range(0, len(keep), render_batch):
            chunk = keep[start : start + render_batch]
            padded = chunk + [chunk[0]] * (render_batch - len(chunk))
            fine = scan_batch(ph, jnp.asarray(poses[padded]), config)
            fg = np.asarray(fine.grade)
            imgs = np.asarray(jnp.round(fine.image * 255)).astype(np.uint8)
            masks = (np.asarray(fine.mask) > 0.5).astype(np.uint8) * 255
            fq, ff = np.asarray(fine.quality), np.asarray(fine.force)
            for j, i in enumerate(chunk):
                c = int(fg[j]) - 1
                if counts[k, c] < quota[k, c]:
                    counts[k, c] += 1
                    records.append(
                        Record(
                            name,
                            poses[i].astype(np.float64),
                            int(fg[j]),
                            float(fq[j]),
                            float(ff[j]),
                            imgs[j],
                            masks[j],
                        )
                    )
        if progress is not None:
            progress(b, counts.sum(0), quota.sum(0))
    if not np.all(counts >= quota):
        raise RuntimeError(
            f"could not balance the grades in {max_batches} batches: got "
            f"{counts.tolist()}, want {quota.tolist()}; raise max_batches"
        )
    return records


def assign_splits(grades: np.ndarray, n_val: int, seed: int) -> np.ndarray:
    """Stratified split: an array of 'train'/'val' with ``n_val`` val entries, spread over the
    grades in proportion to their counts (largest remainder), picked by a seeded permutation."""
    grades = np.asarray(grades)
    n = len(grades)
    if not 0 <= n_val <= n:
        raise ValueError(f"n_val must be in [0, {n}], got {n_val}")
    classes = np.unique(grades)
    counts = np.array([(grades == c).sum() for c in classes])
    exact = counts * n_val / max(n, 1)
    take = np.floor(exact).astype(int)
    order = np.argsort(-(exact - take), kind="stable")
    take[order[: n_val - take.sum()]] += 1
    rng = np.random.default_rng(seed)
    split = np.full(n, "train", dtype=object)
    for c, t in zip(classes, take, strict=True):
        idx = np.flatnonzero(grades == c)
        split[rng.permutation(idx)[:t]] = "val"
    return split


def mask_polygons(mask: np.ndarray) -> list[list[list[int]]]:
    """Outer contour of the largest blob of a 0/255 mask as ``[[[x, y], ...]]``; ``[]`` if empty."""
    import cv2

    contours, _ = cv2.findContours(
        (mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    if not contours:
        return []
    c = max(contours, key=cv2.contourArea)
    return [[[int(x), int(y)] for x, y in c.reshape(-1, 2)]]


def write_dataset(root: str, records: Sequence[Record], *, n_val: int, seed: int = 0) -> str:
    """Write ``records`` under ``root`` in the layout of the module docstring; returns the
    manifest path."""
    import cv2

    split = assign_splits(np.array([r.grade for r in records]), n_val, seed)
    for g in range(1, 6):
        os.makedirs(os.path.join(root, "images", str(g)), exist_ok=True)
    os.makedirs(os.path.join(root, "masks"), exist_ok=True)
    os.makedirs(os.path.join(root, "polygons"), exist_ok=True)
    manifest = os.path.join(root, "manifest.csv")
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(MANIFEST_FIELDS)
        for i, (r, s) in enumerate(zip(records, split, strict=True)):
            rid = f"{i:06d}"
            img = f"images/{r.grade}/{rid}.png"
            msk = f"masks/{rid}.png"
            poly = f"polygons/{rid}.json"
            if not (
                cv2.imwrite(os.path.join(root, img), r.image)
                and cv2.imwrite(os.path.join(root, msk), r.mask)
            ):
                raise OSError(f"could not write PNGs under {root}")
            with open(os.path.join(root, poly), "w") as pf:
                json.dump(
                    {
                        "image": img,
                        "width": int(r.image.shape[1]),
                        "height": int(r.image.shape[0]),
                        "polygons": mask_polygons(r.mask),
                    },
                    pf,
                )
            w.writerow(
                [
                    rid,
                    s,
                    r.grade,
                    f"{r.quality:.6f}",
                    r.phantom,
                    *(f"{v:.6g}" for v in r.pose),
                    f"{r.force:.4f}",
                    img,
                    msk,
                    poly,
                ]
            )
    return manifest


def read_manifest(root: str) -> list[dict[str, str]]:
    """The rows of ``ROOT/manifest.csv`` as dicts (strings, as written)."""
    with open(os.path.join(root, "manifest.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def contact_sheet(
    path: str,
    phantoms: Sequence[str] = ("P0", "P1", "P2"),
    config: ScanConfig = _DEFAULT_CONFIG,
    poses: np.ndarray | None = None,
) -> str:
    """A PNG grid of scans: one row per phantom, one column per pose, the ground-truth mask outline
    in red and ``grade / quality / force`` in each title. Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if poses is None:
        poses = np.array(
            [
                [0.006, 0.000, 14.0, -0.05, 0.05, 0.10],  # near the best view
                [0.025, -0.006, 10.0, 0.10, 0.10, 0.30],  # off-centre, tilted
                [-0.030, 0.010, 8.0, -0.15, -0.15, -0.40],  # far off, oblique
                [0.000, 0.015, 12.0, 0.20, 0.00, 0.00],  # out-of-plane section
                [0.006, 0.000, 5.0, 0.00, 0.20, 0.10],  # low force, rocked: edge dropout
                [0.006, 0.000, 0.5, 0.00, 0.00, 0.10],  # barely touching: not coupled
            ],
            dtype=np.float32,
        )
    fig, axes = plt.subplots(
        len(phantoms), len(poses), figsize=(2.2 * len(poses), 2.4 * len(phantoms)), squeeze=False
    )
    for i, name in enumerate(phantoms):
        s = scan_batch(PHANTOMS[name], jnp.asarray(poses), config)
        for j in range(len(poses)):
            ax = axes[i, j]
            ax.imshow(np.asarray(s.image[j]), cmap="gray", vmin=0, vmax=1)
            if float(s.mask[j].sum()) > 0:
                ax.contour(np.asarray(s.mask[j]), [0.5], colors="r", linewidths=0.6)
            ax.set_title(
                f"{name} grade {int(s.grade[j])} q={float(s.quality[j]):.2f}\n"
                f"f={float(s.force[j]):.1f} N CNR={float(min(s.cnr_anterior[j], s.cnr_posterior[j])):.1f}",
                fontsize=7,
            )
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def grade_sheets(
    out_dir: str,
    phantoms: Sequence[str] = ("P0", "P1", "P2"),
    config: ScanConfig = _DEFAULT_CONFIG,
    *,
    per_phantom: int = 4,
    n_poses: int = 256,
    seed: int = 0,
) -> list[str]:
    """One PNG per grade, ``out_dir/grade_<g>.png``: ``per_phantom`` scans of that grade per
    phantom (rows), the first ones of a Latin hypercube of ``n_poses`` poses over region A
    (``jax.random.key(seed)``), with the mask outline in red and the rubric's measurements in each
    title (v completeness, a size, CNR of the weaker wall, s sharpness). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = np.asarray(space.latin_hypercube(jax.random.key(seed), n_poses))
    scans = {name: jax.tree_util.tree_map(np.asarray, scan_batch(PHANTOMS[name],
                                                                 jnp.asarray(poses), config))
             for name in phantoms}
    paths = []
    for grade in range(1, 6):
        fig, axes = plt.subplots(len(phantoms), per_phantom,
                                 figsize=(2.3 * per_phantom, 2.6 * len(phantoms)), squeeze=False)
        for i, name in enumerate(phantoms):
            s = scans[name]
            idx = np.flatnonzero(s.grade == grade)[:per_phantom]
            for j in range(per_phantom):
                ax = axes[i, j]
                ax.axis("off")
                if j >= len(idx):
                    continue
                k = int(idx[j])
                ax.imshow(s.image[k], cmap="gray", vmin=0, vmax=1)
                if s.mask[k].sum() > 0:
                    ax.contour(s.mask[k], [0.5], colors="r", linewidths=0.6)
                cnr = min(float(s.cnr_anterior[k]), float(s.cnr_posterior[k]))
                ax.set_title(f"{name} g{grade} q={float(s.quality[k]):.2f} f={poses[k, 2]:.0f}N\n"
                             f"v={float(s.completeness[k]):.2f} a={float(s.visible[k]):.2f} "
                             f"CNR={cnr:.1f} s={float(s.sharpness[k]):.2f}", fontsize=6.5)
        fig.suptitle(f"grade {grade}", fontsize=9)
        fig.tight_layout()
        path = os.path.join(out_dir, f"grade_{grade}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
