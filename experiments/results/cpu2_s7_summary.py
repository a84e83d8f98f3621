"""Summary of issue 11's measurements: jaxus (20 keys) vs BoTorch on the keys it ran (same designs).

    python experiments/results/cpu2_s7_summary.py   # from the repository root
"""
import glob
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
FNS = ["hartmann6", "levy6", "styblinski_tang6", "ackley6"]


def botorch_by_key():
    out = {f: {} for f in FNS}
    files = [os.path.join(HERE, "cpu2_s6_vs_botorch_botorch.json")] + sorted(
        p for p in glob.glob(os.path.join(HERE, "cpu2_s7_vs_botorch_botorch_*.json"))
        if "matern" not in p)
    for path in files:
        r = json.load(open(path))
        for f, d in r["botorch"].items():
            keys = d.get("run_keys", list(range(len(d["regret"]))))
            for k, v in zip(keys, d["regret"], strict=True):
                out[f][k] = v
    return out


def ms(x):
    x = np.asarray(x, float)
    se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return f"{x.mean():.3g} ± {se:.2g}"


def main():
    bt = botorch_by_key()
    runs = {
        "s6 ard_matern52 (zero mean)": ("cpu2_s6_vs_botorch_jaxus.json", "ard_matern52"),
        "s6 ard_rbf (zero mean)": ("cpu2_s6_vs_botorch_jaxus.json", "ard_rbf"),
        "s6 rbf (paper)": ("cpu2_s6_vs_botorch_jaxus.json", "rbf"),
        "s7 ard_matern52 (constant mean)": ("cpu2_s7_vs_botorch_jaxus.json", "ard_matern52"),
        "s7 ard_rbf (constant mean)": ("cpu2_s7_vs_botorch_jaxus.json", "ard_rbf"),
    }
    print("| function | model | jaxus 20 keys | jaxus on BoTorch's keys | BoTorch | keys | wins (paired) |")
    print("|---|---|---|---|---|---|---|")
    for f in FNS:
        keys = sorted(bt[f])
        b = [bt[f][k] for k in keys]
        for label, (fname, m) in runs.items():
            path = os.path.join(HERE, fname)
            if not os.path.exists(path):
                continue
            r = np.asarray(json.load(open(path))["jaxus"][m][f]["regret"])
            j = r[keys]
            wins = int(np.sum(j <= np.asarray(b)))
            print(f"| {f} | {label} | {ms(r)} | {ms(j)} | {ms(b)} | {len(keys)} | {wins}/{len(keys)} |")


if __name__ == "__main__":
    main()
