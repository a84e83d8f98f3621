"""The ``jaxus`` command: a thin shell over the pure core (argument parsing, files, printing)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxus", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    _add_simulate_dataset(sub)
    return parser


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="BO vs random search on an analytic 6-D function over region A")
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--kernel", choices=["rbf", "deep"], default="rbf")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from jaxus.experiments_support import demo

    return demo(args)


def _add_simulate_dataset(sub) -> None:
    p = sub.add_parser(
        "simulate-dataset",
        help="write the simulated image-quality dataset (PNG classes 1..5, masks, polygons)",
    )
    p.add_argument("--out", required=True, help="dataset root directory")
    p.add_argument("--n", type=int, default=2290, help="number of images (paper: 2290)")
    p.add_argument(
        "--val-fraction", type=float, default=0.1, help="share in the val split (2290 -> 229)"
    )
    p.add_argument("--size", type=int, default=224, help="image side in pixels")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phantoms", default="P0,P1,P2", help="comma-separated phantom names")
    p.add_argument("--preview", action="store_true", help="also write ROOT/contact_sheet.png")
    p.set_defaults(func=_run_simulate_dataset)


def _run_simulate_dataset(args) -> int:
    import os

    import jax

    from jaxus.phantom import ScanConfig
    from jaxus.phantom.dataset import contact_sheet, sample_balanced, write_dataset

    phantoms = tuple(p.strip() for p in args.phantoms.split(",") if p.strip())
    if args.size < 8 or args.n < 5 or not 0 <= args.val_fraction < 1:
        raise SystemExit("need --size >= 8, --n >= 5 and 0 <= --val-fraction < 1")
    config = ScanConfig(image_size=(args.size, args.size))
    os.makedirs(args.out, exist_ok=True)

    def progress(b, counts, quota):
        print(f"batch {b}: per-grade {counts.tolist()} of {quota.tolist()}", flush=True)

    key = jax.random.key(args.seed)
    records = sample_balanced(key, args.n, phantoms, config, progress=progress)
    n_val = round(args.n * args.val_fraction)
    manifest = write_dataset(args.out, records, n_val=n_val, seed=args.seed)
    print(f"wrote {len(records)} images ({len(records) - n_val} train, {n_val} val): {manifest}")
    if args.preview:
        print("contact sheet:", contact_sheet(os.path.join(args.out, "contact_sheet.png"), phantoms,
                                              config))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
