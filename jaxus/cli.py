"""The ``jaxus`` command: a thin shell over the pure core (argument parsing, files, printing)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxus", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    _add_iqe(sub)
    return parser


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="BO vs random search on an analytic 6-D function over region A")
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--kernel", choices=["rbf", "deep"], default="rbf")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_demo)


def _add_iqe(sub) -> None:
    """train-iqe, eval-iqe, score, pack-iqe-data (image-quality estimators; issue 5)."""
    from jaxus.iqe_flax.commands import add_subcommands

    add_subcommands(sub)


def _run_demo(args) -> int:
    from jaxus.experiments_support import demo

    return demo(args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
