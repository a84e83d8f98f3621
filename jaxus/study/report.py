"""The study's numbers and report: per-cell metrics, DK-vs-RBF headline numbers, the methods
table, Markdown/CSV/PNG.

Definitions (the paper does not spell them out; these are ours):

* HQR sample: an evaluation with q > 0.8 on the feedback used in the loop (the trained IQE);
  counted over the ``n_steps`` BO steps (the initial design, which is the same for every method
  by construction — LHS excepted, whose design is the head of its own hypercube — is excluded).
  ``*_gt`` fields count the simulator's ground truth instead.
* steps to first HQR: the 1-based index of the first evaluation with q > 0.8, counting the initial
  design; the median is over the runs that reach HQR (``null`` when none does).
* evaluations to first HQR (methods table): the same index with runs that never reach HQR counted
  as ``n_init + n_steps + 1`` (censored), so the median is over all runs.
* bootstrap 95% CI (methods table): percentile bootstrap of the statistic over the cell's runs
  (2000 resamples, fixed seed).
* the best method of a (feedback, phantom): the highest mean HQR samples per run; "tied" are the
  methods whose bootstrap 95% CI of the difference to the best includes 0.
* % more HQR samples for DK than RBF (per feedback): 100 · (mean_DK − mean_RBF) / mean_RBF of the
  HQR samples per run, pooled over phantoms; its 95% CI is a percentile bootstrap that resamples
  runs within every cell (2000 resamples, fixed seed).
* 95% CIs of per-cell means: Student t (shown when a cell has >= 5 runs).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np

__all__ = ["HQR", "summarise", "write_report"]

HQR = 0.8
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042, 60: 2.000, 120: 1.980}


def _t975(dof: int) -> float:
    ks = sorted(_T975)
    for k in ks:
        if dof <= k:
            return _T975[k]
    return 1.96


def _mean_ci(x: np.ndarray) -> tuple[float, float, float] | None:
    x = np.asarray(x, np.float64)
    n = len(x)
    if n < 5:
        return None
    m, s = float(x.mean()), float(x.std(ddof=1))
    h = _t975(n - 1) * s / math.sqrt(n)
    return m, m - h, m + h


def _first_hqr(q: np.ndarray) -> np.ndarray:
    """(R, T) -> (R,) 1-based index of the first q > HQR, NaN if never."""
    hit = q > HQR
    idx = np.argmax(hit, axis=-1).astype(np.float64) + 1
    return np.where(hit.any(-1), idx, np.nan)


def _pct_more(dk: list[np.ndarray], rbf: list[np.ndarray]) -> float | None:
    a, b = np.mean(np.concatenate(dk)), np.mean(np.concatenate(rbf))
    return None if b == 0 else float(100.0 * (a - b) / b)


def _boot(x: np.ndarray, stat, rng, n_boot: int) -> np.ndarray:
    """(n_boot,) values of ``stat`` (a reduction over axis 1) on resamples of the runs ``x``."""
    x = np.asarray(x, np.float64)
    return stat(x[rng.integers(0, len(x), (n_boot, len(x)))], axis=1)


def _boot_ci(x, stat, rng, n_boot: int) -> list[float]:
    b = _boot(x, stat, rng, n_boot)
    return [float(np.percentile(b, 2.5)), float(np.percentile(b, 97.5))]


def _methods_summary(per: dict, methods, feedbacks, phantoms, rng, n_boot: int) -> dict:
    """Per (feedback, phantom): the best method by mean HQR samples and the methods tied with it
    (bootstrap 95% CI of the difference of means includes 0)."""
    out = {}
    for fb in feedbacks:
        for ph in phantoms:
            means = {m: float(per[(m, fb, ph)].mean()) for m in methods}
            best = max(means, key=means.get)
            tied = []
            for m in methods:
                if m == best:
                    continue
                diff = (_boot(per[(best, fb, ph)], np.mean, rng, n_boot)
                        - _boot(per[(m, fb, ph)], np.mean, rng, n_boot))
                if np.percentile(diff, 2.5) <= 0.0:
                    tied.append(m)
            out[f"{fb}/{ph}"] = {"best": best, "tied_with_best": tied, "hqr_samples_mean": means}
    return out


def summarise(q, best_so_far, gt, methods, feedbacks, phantoms, n_init: int,
              n_boot: int = 2000, seed: int = 0) -> dict:
    """The study's summary from traces.

    Args:
      q, best_so_far, gt: (K, F, P, R, T) in-loop qualities, their running max, ground truth.
      methods, feedbacks, phantoms: names of the K, F, P axes.
      n_init: initial-design evaluations at the start of each trace.

    Returns:
      ``{"cells": [...], "feedbacks": {fb: {...}}, "hqr_threshold": 0.8, ...}`` (JSON-ready).
    """
    q, best_so_far, gt = (np.asarray(a, np.float64) for a in (q, best_so_far, gt))
    cells = []
    per = {}
    rng = np.random.default_rng(seed)
    censored = q.shape[-1] + 1
    for ki, k in enumerate(methods):
        for fi, fb in enumerate(feedbacks):
            for pi, ph in enumerate(phantoms):
                qq, gg = q[ki, fi, pi], gt[ki, fi, pi]
                hqr = (qq[:, n_init:] > HQR).sum(-1)
                hqr_gt = (gg[:, n_init:] > HQR).sum(-1)
                first = _first_hqr(qq)
                final = best_so_far[ki, fi, pi, :, -1]
                per[(k, fb, ph)] = hqr
                reached = ~np.isnan(first)
                c = {
                    "phantom": ph, "feedback": fb, "method": k, "n_runs": int(qq.shape[0]),
                    "hqr_samples_mean": float(hqr.mean()),
                    "hqr_samples_sd": float(hqr.std(ddof=1)) if len(hqr) > 1 else 0.0,
                    "median_steps_to_first_hqr": float(np.median(first[reached])) if reached.any()
                    else None,
                    "share_reaching_hqr": float(reached.mean()),
                    "final_best_mean": float(final.mean()),
                    "final_best_sd": float(final.std(ddof=1)) if len(final) > 1 else 0.0,
                    "hqr_samples_gt_mean": float(hqr_gt.mean()),
                    "share_reaching_hqr_gt": float((gg > HQR).any(-1).mean()),
                    "final_best_gt_mean": float(gg.max(-1).mean()),
                    "mean_q_gt_agreement": float(np.mean(np.abs(qq - gg))),
                }
                ci = _mean_ci(hqr)
                if ci is not None:
                    c["hqr_samples_ci95"] = [ci[1], ci[2]]
                ci = _mean_ci(final)
                if ci is not None:
                    c["final_best_ci95"] = [ci[1], ci[2]]
                evals = np.where(reached, first, censored)
                c["evals_to_first_hqr_median"] = float(np.median(evals))
                if len(hqr) >= 5:
                    c["boot_ci95"] = {
                        "hqr_samples_mean": _boot_ci(hqr, np.mean, rng, n_boot),
                        "evals_to_first_hqr_median": _boot_ci(evals, np.median, rng, n_boot),
                        "final_best_mean": _boot_ci(final, np.mean, rng, n_boot)}
                cells.append(c)
    fbs = {}
    rng = np.random.default_rng(seed)  # its own stream: the DK-vs-RBF CI does not depend on K
    if "deep" in methods and "rbf" in methods:
        for fb in feedbacks:
            dk = [per[("deep", fb, ph)] for ph in phantoms]
            rbf = [per[("rbf", fb, ph)] for ph in phantoms]
            entry = {"pct_more_hqr_dk_vs_rbf": _pct_more(dk, rbf),
                     "hqr_samples_dk_mean": float(np.mean(np.concatenate(dk))),
                     "hqr_samples_rbf_mean": float(np.mean(np.concatenate(rbf)))}
            if min(len(x) for x in dk + rbf) >= 5:
                boots = []
                for _ in range(n_boot):
                    rs = [x[rng.integers(0, len(x), len(x))] for x in dk]
                    rr = [x[rng.integers(0, len(x), len(x))] for x in rbf]
                    v = _pct_more(rs, rr)
                    if v is not None:
                        boots.append(v)
                if boots:
                    entry["pct_more_hqr_ci95"] = [float(np.percentile(boots, 2.5)),
                                                  float(np.percentile(boots, 97.5))]
            fbs[fb] = entry
    ranking = (_methods_summary(per, methods, feedbacks, phantoms, rng, n_boot)
               if len(methods) > 1 and min(len(v) for v in per.values()) >= 5 else {})
    return {"hqr_threshold": HQR, "n_init": int(n_init), "n_steps": int(q.shape[-1] - n_init),
            "cells": cells, "feedbacks": fbs, "methods": list(methods), "best_method": ranking,
            "definitions": __doc__.split("Definitions", 1)[1].strip()}


def _num(x: float, nd: int) -> str:
    """``x`` to ``nd`` decimals, without the sign of a value that rounds to zero ("-0.0")."""
    return f"{round(float(x), nd) + 0.0:.{nd}f}"


def _fmt(v, nd=2):
    if v is None:
        return "–"
    if isinstance(v, float):
        return _num(v, nd)
    return str(v)


def _table(summary: dict) -> str:
    rows = ["| phantom | feedback | method | runs | HQR samples/run | median steps to HQR | "
            "share reaching HQR | final best | HQR samples/run (ground truth) |",
            "|---|---|---|---|---|---|---|---|---|"]
    for c in summary["cells"]:
        hq = _fmt(c["hqr_samples_mean"], 1)
        if "hqr_samples_ci95" in c:
            lo, hi = c["hqr_samples_ci95"]
            hq += f" [{_num(lo, 1)}, {_num(hi, 1)}]"
        rows.append(f"| {c['phantom']} | {c['feedback']} | {c['method']} | {c['n_runs']} | {hq} | "
                    f"{_fmt(c['median_steps_to_first_hqr'], 1)} | "
                    f"{_fmt(c['share_reaching_hqr'])} | {_fmt(c['final_best_mean'], 3)} | "
                    f"{_fmt(c['hqr_samples_gt_mean'], 1)} |")
    return "\n".join(rows)


def more_or_fewer(pct: float | None) -> str:
    """"12.3% more" / "4.5% fewer" / "n/a% more" for a signed percentage."""
    if pct is None:
        return "n/a% more"
    return f"{_num(pct, 1)}% more" if round(pct, 1) >= 0 else f"{_num(-pct, 1)}% fewer"


def _headline(summary: dict) -> str:
    lines = []
    for fb, e in summary["feedbacks"].items():
        if e["hqr_samples_dk_mean"] == 0 and e["hqr_samples_rbf_mean"] == 0:
            s = f"- {fb}: neither DK nor RBF has an HQR sample (q > 0.8) in any run"
        else:
            s = f"- {fb}: DK has {more_or_fewer(e['pct_more_hqr_dk_vs_rbf'])} HQR samples than " \
                f"RBF ({e['hqr_samples_dk_mean']:.1f} vs {e['hqr_samples_rbf_mean']:.1f} per run)"
        if "pct_more_hqr_ci95" in e:
            lo, hi = e["pct_more_hqr_ci95"]
            s += f", 95% CI [{_num(lo, 1)}, {_num(hi, 1)}]%"
        paper = {"qc": "61.76%", "qs": "56.68%"}.get(fb, "–")
        lines.append(s + f" (paper: {paper})")
    for c in summary["cells"]:
        if c["phantom"] == "P2":
            if c["method"] not in ("deep", "rbf"):
                continue
            lines.append(f"- P2, {c['feedback']}, {c['method']}: {c['share_reaching_hqr'] * 100:.0f}% "
                         f"of runs reach HQR (paper: DK 5/5, RBF 3/5)")
    return "\n".join(lines)


def _ci(c: dict, key: str, nd: int) -> str:
    v = _fmt(c[key], nd)
    if key in c.get("boot_ci95", {}):
        lo, hi = c["boot_ci95"][key]
        v += f" [{_num(lo, nd)}, {_num(hi, nd)}]"
    return v


def methods_table(summary: dict) -> str:
    """Per feedback and phantom, one row per method: HQR samples per run, evaluations to first
    HQR (median, censored) and final best-so-far, each with its bootstrap 95% CI."""
    rows = ["| feedback | phantom | method | runs | HQR samples/run [95% CI] | evaluations to first "
            "HQR, median [95% CI] | share reaching HQR | final best-so-far [95% CI] |",
            "|---|---|---|---|---|---|---|---|"]
    for c in sorted(summary["cells"], key=lambda c: (c["feedback"], c["phantom"])):
        rows.append(f"| {c['feedback']} | {c['phantom']} | {c['method']} | {c['n_runs']} | "
                    f"{_ci(c, 'hqr_samples_mean', 1)} | {_ci(c, 'evals_to_first_hqr_median', 1)} "
                    f"| {_fmt(c['share_reaching_hqr'])} | {_ci(c, 'final_best_mean', 3)} |")
    return "\n".join(rows)


def winners(summary: dict) -> str:
    """One line per (feedback, phantom): the method with the most HQR samples and those tied."""
    lines = []
    for cell, e in summary.get("best_method", {}).items():
        if e["hqr_samples_mean"][e["best"]] == 0:  # a tie at zero names no winner
            lines.append(f"- {cell}: no method has an HQR sample (q > 0.8) in any run")
            continue
        tied = (f"; not distinguishable from it (bootstrap 95% CI of the difference includes 0): "
                f"{', '.join(e['tied_with_best'])}" if e["tied_with_best"] else
                "; every other method has fewer (CI of the difference excludes 0)")
        lines.append(f"- {cell}: most HQR samples per run with **{e['best']}** "
                     f"({e['hqr_samples_mean'][e['best']]:.1f}){tied}")
    return "\n".join(lines)


def write_csv(path: Path, summary: dict) -> None:
    keys = [k for k in summary["cells"][0] if not k.endswith("ci95")]  # boot_ci95 too
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys + ["hqr_samples_ci95_lo", "hqr_samples_ci95_hi"])
        for c in summary["cells"]:
            ci = c.get("hqr_samples_ci95", [None, None])
            w.writerow([c[k] for k in keys] + ci)


_COLORS = {"deep": "tab:red", "rbf": "tab:blue", "random": "tab:gray", "lhs": "tab:brown",
           "ard_rbf": "tab:green", "ard_matern52": "tab:olive", "turbo": "tab:purple",
           "dkl": "tab:orange"}
_LABELS = {"deep": "DK", "rbf": "RBF"}


def plot_traces(path: Path, q, best, methods, feedbacks, phantoms, fi: int, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P = len(phantoms)
    fig, axes = plt.subplots(2, P, figsize=(4 * P, 6), squeeze=False, sharex=True)
    for pi, ph in enumerate(phantoms):
        for ki, k in enumerate(methods):
            for row, arr in enumerate((q, best)):
                a = np.asarray(arr[ki, fi, pi], np.float64)
                a = np.where(np.isfinite(a), a, np.nan)
                t = np.arange(1, a.shape[-1] + 1)
                m, s = np.nanmean(a, 0), np.nanstd(a, 0)
                ax = axes[row, pi]
                ax.plot(t, m, color=_COLORS.get(k), label=_LABELS.get(k, k))
                if len(methods) <= 2:  # with more methods the bands hide each other
                    ax.fill_between(t, m - s, m + s, color=_COLORS.get(k), alpha=0.2)
        axes[0, pi].set_title(f"{ph}")
        axes[0, pi].axhline(HQR, color="gray", ls=":", lw=1)
        axes[1, pi].axhline(HQR, color="gray", ls=":", lw=1)
        axes[1, pi].set_xlabel("evaluation")
    axes[0, 0].set_ylabel("quality (mean ± SD)")
    axes[1, 0].set_ylabel("best so far (mean ± SD)")
    axes[0, 0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_dk(path: Path, dkdata: dict, curves: dict, feedbacks) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    poses = dkdata["poses"]
    fb = feedbacks[0]
    sc = axes[0].scatter(poses[:, 0] * 1000, poses[:, 2], c=dkdata[fb], s=6, cmap="viridis",
                         vmin=0, vmax=1)
    axes[0].set_xlabel("x (mm)")
    axes[0].set_ylabel("f_z (N)")
    axes[0].set_title(f"(a) DK data: {len(poses)} LHS poses, colour = {fb}")
    fig.colorbar(sc, ax=axes[0])
    for f in feedbacks:
        axes[1].hist(dkdata[f], bins=20, range=(0, 1), alpha=0.5, label=f)
    axes[1].hist(dkdata["gt"], bins=20, range=(0, 1), histtype="step", color="k", label="truth")
    axes[1].set_xlabel("quality")
    axes[1].set_title("(a) quality distribution of the DK data")
    axes[1].legend()
    for f in feedbacks:
        axes[2].plot(curves[f"{f}_train"], label=f"{f} train")
        axes[2].plot(curves[f"{f}_val"], "--", label=f"{f} val")
    axes[2].set_xlabel("epoch")
    axes[2].set_ylabel("MSE")
    axes[2].set_yscale("log")
    axes[2].set_title("(b) Deep-Kernel learning curve")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def timing_lines(bo_timing: dict) -> list[str]:
    """One line per method of the BO stage's ``timing.json``: compile (cold, or warm from the
    persistent cache) and run time side by side; older timing files lack the split."""
    words = {"hit": "warm start (cached XLA executable)", "miss": "cold compile",
             "off": "cold compile (cache off)"}
    lines = []
    for method, t in bo_timing.items():
        if not isinstance(t, dict) or method == "compile_ahead":
            continue
        if method == "evaluate":  # the shared simulator + estimators program (no runs of its own)
            lines.append(f"bo evaluate (simulator + estimators, one program for every method): "
                         f"{words.get(t.get('compile_cache'), 'compile')} {t['compile_s']:.1f} s = "
                         f"trace+lower {t['trace_lower_s']:.1f} + XLA {t['xla_compile_s']:.1f}")
            continue
        kind = words.get(t.get("compile_cache"), "compile")
        if t.get("cached"):
            kind = "runs reused from an earlier study (then: " + kind
        split = (f" = trace+lower {t['trace_lower_s']:.1f} + XLA {t['xla_compile_s']:.1f}"
                 if "xla_compile_s" in t else "")
        lines.append(f"bo {method}: {kind} {t['compile_s']:.1f} s{split}; {t['runs']} runs in "
                     f"{t['run_s']:.1f} s" + (")" if t.get("cached") else ""))
    if "ground_truth_s" in bo_timing:
        lines.append(f"ground-truth re-scan (compile + run): {bo_timing['ground_truth_s']:.1f} s")
    if "compile_ahead" in bo_timing:
        a = bo_timing["compile_ahead"]
        lines.append(f"compiled ahead on {a['threads']} threads: {', '.join(a['programs'])} "
                     f"in {a['compile_wall_s']:.1f} s of wall time "
                     f"(one after the other: {a['sum_compile_s']:.1f} s)")
    return lines


def _environment_lines(machine: dict | None) -> list[str]:
    """The BO stage's machine and library versions (numbers for one config and seed can change
    with the versions of the simulator and the numerical libraries)."""
    if not machine:
        return []
    versions = ", ".join(f"{k} {v}" for k, v in (machine.get("versions") or {}).items() if v)
    cpu = f" (CPU: {machine['cpu']})" if machine.get("cpu") else ""
    return [f"- ran on {machine.get('platform')}{cpu}, Python {machine.get('python')}, devices "
            f"{', '.join(machine.get('devices', []))}" + (f"; {versions}" if versions else "")]


def write_report(d: Path, config, bo_dir: Path, dkdata_dir: Path | None, dk_dir: Path | None,
                 timing: dict | None = None) -> dict:
    """Write summary.json, summary.csv, report.md, fig*.png, traces.npz and config.json into d."""
    d = Path(d)
    z = dict(np.load(Path(bo_dir) / "traces.npz"))
    methods = list(map(str, z["methods"] if "methods" in z else z["kernels"]))  # older: "kernels"
    feedbacks, phantoms = (list(map(str, z[k])) for k in ("feedbacks", "phantoms"))
    summary = summarise(z["q"], z["best_so_far"], z["gt"], methods, feedbacks, phantoms,
                        int(z["n_init"]), seed=config.seed)
    summary["config"] = config.to_dict()
    tfile = Path(bo_dir) / "timing.json"
    if tfile.is_file():
        summary["bo_timing"] = json.loads(tfile.read_text())
    done = Path(bo_dir) / "DONE"  # the machine and library versions that ran the BO stage
    if done.is_file() and done.read_text().strip():
        summary["bo_machine"] = json.loads(done.read_text()).get("machine")
    (d / "summary.json").write_text(json.dumps(summary, indent=2))
    (d / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    write_csv(d / "summary.csv", summary)
    if Path(bo_dir).resolve() != d.resolve():
        shutil.copy2(Path(bo_dir) / "traces.npz", d / "traces.npz")
    figs = []
    for fi, fb in enumerate(feedbacks):
        name = f"fig_{fb}.png"
        what = "DK vs RBF" if sorted(methods) == ["deep", "rbf"] else ", ".join(methods)
        plot_traces(d / name, z["q"], z["best_so_far"], methods, feedbacks, phantoms, fi,
                    f"feedback {fb}: {what} (in-loop quality)")
        figs.append(name)
    if dkdata_dir is not None and dk_dir is not None:
        dkd = dict(np.load(Path(dkdata_dir) / "dkdata.npz"))
        curves = dict(np.load(Path(dk_dir) / "curves.npz"))
        plot_dk(d / "fig4_dk.png", dkd, curves, feedbacks)
        figs.append("fig4_dk.png")
    md = [f"# jaxus study ({config.preset} preset)", "",
          f"{len(phantoms)} phantoms × {len(feedbacks)} feedbacks × {len(methods)} methods "
          f"({', '.join(methods)}), "
          f"{config.runs} runs per cell, {config.n_init} initial + {config.n_steps} BO steps, "
          f"{config.image_size}×{config.image_size} images.", "",
          "## Headline numbers", "", _headline(summary), ""] + (
          ["## Methods (bootstrap 95% CIs over runs)", "", winners(summary), "",
           methods_table(summary), ""] if summary["best_method"] else []) + [
          "## Per cell", "", _table(summary), "",
          "## Timing (BO stage)", ""] + [f"- {line}" for line in timing_lines(
              summary.get("bo_timing", {}))] + _environment_lines(summary.get("bo_machine")) + [
          "", "## Figures", ""] + [f"![{f}]({f})" for f in figs] + [
          "", "## Definitions", "", summary["definitions"], ""]
    (d / "report.md").write_text("\n".join(md))
    return summary
