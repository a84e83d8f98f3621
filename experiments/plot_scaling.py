"""Plot the scaling curves of ``bench_scaling.py`` / ``bench_botorch.py`` JSON files as PNGs.

    python experiments/plot_scaling.py scaling.json botorch_jaxus.json --out docs/

Writes ``scaling_runs.png`` (run time, compile time and peak device memory against the number of
runs at the base number of steps, log axes) and ``scaling_steps.png`` (the same against the
number of steps at a fixed number of runs), one line per kind (GP-EI, closed loop). Points from
several files are pooled (the same point measured twice: the last file wins); only the default
BOConfig's GP-EI points are drawn.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load_points(paths) -> list[dict]:
    """Every finished point of the given JSONs (``points``, or a bench_botorch ``jaxus`` part)."""
    found: dict[tuple, dict] = {}
    for path in paths:
        d = json.loads(Path(path).read_text())
        pts = list(d.get("points", []))
        pts += d.get("jaxus", {}).get("points", []) if isinstance(d.get("jaxus"), dict) else []
        for part in d.get("parts", []):
            pts += part.get("jaxus", {}).get("points", [])
        for p in pts:
            if "run_s_min" in p and p.get("config", "default") == "default":
                found[(p["kind"], p["runs"], p["steps"], p.get("preset"))] = p
    return list(found.values())


LABEL = {"gpei": "GP-EI (Hartmann-6)", "loop": "closed loop"}


def _series(points, kind, axis, fixed):
    other = "steps" if axis == "runs" else "runs"
    pts = sorted((p for p in points if p["kind"] == kind and p[other] == fixed), key=lambda p: p[axis])
    return pts


def plot(points: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for axis in ("runs", "steps"):
        fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
        any_line = False
        for kind in ("gpei", "loop"):
            pts_k = [p for p in points if p["kind"] == kind]
            if not pts_k:
                continue
            other = "steps" if axis == "runs" else "runs"
            # the fixed value of the other axis: the one with the most points
            vals = [p[other] for p in pts_k]
            fixed = max(set(vals), key=vals.count)
            pts = _series(points, kind, axis, fixed)
            if len(pts) < 2:
                continue
            any_line = True
            x = [p[axis] for p in pts]
            device = pts[0].get("device", "")
            lab = f"{LABEL[kind]}, {fixed} {other}"
            ax_t.plot(x, [p["run_s_min"] for p in pts], "o-", label=f"{lab}: run")
            ax_t.plot(x, [p["compile_s"] for p in pts], "s--", label=f"{lab}: compile (cold)")
            peak = [p.get("peak_bytes_in_use") for p in pts]
            if all(v for v in peak):
                ax_m.plot(x, [v / 2**20 for v in peak], "o-", label=f"{lab}: peak in use")
            tmp = [p.get("memory_analysis", {}).get("temp_size_in_bytes") for p in pts]
            if all(v is not None for v in tmp):
                ax_m.plot(x, [max(v, 1) / 2**20 for v in tmp], "s--", label=f"{lab}: XLA temp (static)")
        if not any_line:
            plt.close(fig)
            continue
        for ax in (ax_t, ax_m):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(f"number of {axis}")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
        ax_t.set_ylabel("seconds")
        ax_m.set_ylabel("device memory (MiB)")
        fig.suptitle(f"jaxus scaling against the number of {axis} ({device})")
        fig.tight_layout()
        path = out / f"scaling_{axis}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs"))
    args = ap.parse_args(argv)
    for p in plot(load_points(args.json), args.out):
        print("wrote", p)


if __name__ == "__main__":
    main()
