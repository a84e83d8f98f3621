"""``jaxus scan``: BO online on a robot (simulated or a Sawyer), crash-safe and resumable.

A thin shell: it parses arguments, builds the safety limits, the robot, the scorer and the compiled
BO, and hands them to :func:`jaxus.robot.online.run_scan`. Registered in ``jaxus/cli.py``.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

__all__ = ["add_subcommands", "EXIT_BAD_INPUT", "EXIT_ROBOT_FAULT"]

EXIT_BAD_INPUT = 2
EXIT_ROBOT_FAULT = 3


def _floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise ValueError(f"{flag} needs {n} comma-separated numbers (x, y, f_z, roll, pitch, yaw), "
                         f"got {text!r}")
    return vals


def add_subcommands(sub) -> None:
    p = sub.add_parser(
        "scan",
        help="BO online on a robot: propose a pose, move, score the image, log (fsync), repeat",
        description="Online BO of the probe pose. Every observation is appended to OUT/log.jsonl "
                    "and fsync'ed before the next move; --resume continues an interrupted run with "
                    "the same proposals.",
    )
    p.add_argument("--robot", choices=["sim", "sawyer"], required=True)
    p.add_argument("--kernel", choices=["rbf", "deep"], default="rbf")
    p.add_argument("--feedback", choices=["qc", "qs", "gt"], default="qc",
                   help="qc: classifier, qs: U-Net (both need --estimator); gt: the simulator's "
                        "ground truth (--robot sim only)")
    p.add_argument("--estimator", default=None,
                   help="estimator directory (jaxus train-iqe), or a jaxus study directory")
    p.add_argument("--deep-kernel", default=None,
                   help="φ_D file (deep_kernel.save), or a jaxus study directory (for --kernel deep)")
    p.add_argument("--out", required=True, help="run directory: log.jsonl, images/, report.md")
    p.add_argument("--resume", action="store_true", help="continue the run logged in --out")
    p.add_argument("--steps", type=int, default=50, help="BO steps after the design (paper: 50)")
    p.add_argument("--init", type=int, default=5, help="initial Latin-hypercube poses")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--f-min", type=float, default=None,
                   help="contact minimum (N): q = 0 below it (default: the phantom's for --robot "
                        "sim, 0 for sawyer)")
    p.add_argument("--expectation", action="store_true", help="q_c as the expected grade")
    g = p.add_argument_group("safety")
    g.add_argument("--max-force", type=float, default=20.0, help="largest commanded/measured force (N)")
    g.add_argument("--max-step", default=None, metavar="DX,DY,DF,DR,DP,DYAW",
                   help="largest change per axis between consecutive poses (default: none)")
    g.add_argument("--clamp", action="store_true",
                   help="clamp a pose into the limits instead of refusing it (never a NaN)")
    g.add_argument("--watchdog", type=float, default=30.0,
                   help="seconds without an observation before the probe is retracted")
    g = p.add_argument_group("--robot sim")
    g.add_argument("--phantom", default="P0", help="P0, P1 or P2")
    g.add_argument("--image-size", type=int, default=None,
                   help="simulated image side (default: the estimator's input size, else 224)")
    g.add_argument("--sim-force-noise", type=float, default=0.0, help="SD of the measured force (N)")
    g = p.add_argument_group("--robot sawyer")
    g.add_argument("--robot-config", default=None, help="TOML file: ROS, scan frame, capture, motion")
    p.add_argument("--quiet", action="store_true", help="no per-step status line")
    p.set_defaults(func=_scan)


def _limits(args):
    from jaxus.robot.safety import SafetyLimits

    step = None if args.max_step is None else _floats(args.max_step, 6, "--max-step")
    return SafetyLimits(max_force=args.max_force, max_step=step, clamp=args.clamp)


def _build(args):
    """(robot, bo_config, scorer, header, compile seconds) from the arguments; no motion yet."""
    import time

    from jaxus import bo, deep_kernel
    from jaxus.robot import scoring
    from jaxus.robot.online import OnlineBO

    if args.steps < 0 or args.init < 1:
        raise ValueError(f"need --steps >= 0 and --init >= 1, got {args.steps}, {args.init}")
    if args.feedback == "gt" and args.robot != "sim":
        raise ValueError("--feedback gt (the simulator's ground truth) needs --robot sim")
    limits = _limits(args)
    if args.robot == "sim":
        from jaxus.phantom import PHANTOMS

        if args.phantom not in PHANTOMS:
            raise ValueError(f"--phantom {args.phantom!r}: allowed {sorted(PHANTOMS)}")
        if args.image_size is not None and args.image_size < 8:
            raise ValueError(f"--image-size must be >= 8 pixels, got {args.image_size}")
    elif args.robot_config is None:
        raise ValueError("--robot sawyer needs --robot-config FILE (see docs/robot.md)")
    else:
        from jaxus.robot.sawyer import load_config

        load_config(args.robot_config)  # a bad key or value is refused before any compile
    header = {"robot": args.robot, "feedback": args.feedback, "expectation": args.expectation,
              "limits": {"low": limits.low, "high": limits.high, "max_force": limits.max_force,
                         "max_step": limits.max_step, "clamp": limits.clamp}}
    est_dir = None
    if args.feedback != "gt":
        if args.estimator is None:
            raise ValueError(f"--feedback {args.feedback} needs --estimator DIR (or use --feedback gt "
                             f"with --robot sim)")
        est_dir = scoring.find_estimator(args.estimator, args.feedback)
        est_meta = scoring.check_estimator(est_dir, args.feedback)  # before any compile
        header["estimator_path"] = str(est_dir.resolve())
        header["estimator_sha256"] = scoring.digest(est_dir / "meta.json", est_dir / "variables.msgpack")
    dk = None
    if args.kernel == "deep":
        if args.deep_kernel is None:
            raise ValueError("--kernel deep needs --deep-kernel (a φ_D file or a study directory)")
        dk_path = scoring.find_deep_kernel(args.deep_kernel, "qc" if args.feedback == "gt" else args.feedback)
        dk = deep_kernel.load(dk_path)
        header["deep_kernel_path"] = str(Path(dk_path).resolve())
        header["deep_kernel_sha256"] = scoring.digest(dk_path)
    # the BO searches the box the safety gate allows (region A unless narrowed)
    config = bo.BOConfig(n_steps=args.steps, n_init=args.init, kernel=args.kernel,
                         deep_kernel_params=dk, low=limits.low, high=limits.high)
    # the BO compiles before the robot connects: nothing heavy runs while a real robot waits
    bo_ = OnlineBO(config)
    t0 = time.perf_counter()
    if args.robot == "sim":
        from jaxus.phantom import PHANTOMS, ScanConfig
        from jaxus.robot.sim import SimRobot

        size = args.image_size
        if size is None and est_dir is not None:
            size = int(est_meta["config"]["input"]["size"])
        size = 224 if size is None else size
        if size < 8:
            raise ValueError(f"--image-size must be >= 8 pixels, got {size}")
        f_min = float(PHANTOMS[args.phantom].min_force) if args.f_min is None else args.f_min
        robot = SimRobot(args.phantom, ScanConfig(image_size=(size, size)), limits=limits,
                         watchdog_s=args.watchdog, force_noise_sd=args.sim_force_noise, seed=args.seed)
        header.update(phantom=args.phantom, image_size=size, sim_force_noise=args.sim_force_noise)
        image_shape = (size, size)
    else:
        from jaxus.robot.sawyer import SawyerRobot

        f_min = 0.0 if args.f_min is None else args.f_min
        robot = SawyerRobot.from_config(args.robot_config, limits=limits, watchdog_s=args.watchdog)
        image_shape = tuple(robot.image_shape)
        header.update(robot_config_path=str(Path(args.robot_config).resolve()),
                      robot_config_sha256=scoring.digest(args.robot_config))
    robot_s = time.perf_counter() - t0
    header["f_min"] = f_min
    try:
        scorer, score_s = scoring.make_scorer(args.feedback, est_dir, f_min=f_min, image_shape=image_shape,
                                              expectation=args.expectation)
    except BaseException:
        robot.close()
        raise
    return robot, bo_, scorer, header, {"robot": robot_s, "estimator": score_s, "bo": bo_.compile_s}


def _terminate(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _scan(args) -> int:
    from jaxus.robot.images import ImageSourceError
    from jaxus.robot.online import run_scan
    from jaxus.robot.protocol import RobotError
    from jaxus.robot.runlog import RunLogError, check_start
    from jaxus.robot.safety import SafetyError

    log = Path(args.out) / "log.jsonl"
    try:
        check_start(log, args.resume)  # a wrong --out/--resume costs no compile
        robot, bo_, scorer, header, compile_s = _build(args)
    except (ValueError, FileNotFoundError, RunLogError) as e:
        print(f"jaxus scan: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (RobotError, ImageSourceError) as e:  # could not connect: nothing has moved
        print(f"jaxus scan: cannot start the robot: {e}", file=sys.stderr)
        return EXIT_ROBOT_FAULT
    from jaxus import compile_cache

    cache = compile_cache.stats()
    print("compiled before the first move (s): " + ", ".join(f"{k} {v:.1f}" for k, v in compile_s.items())
          + f" (XLA cache: {cache['hits']} hits, {cache['misses']} misses)", file=sys.stderr)
    status = (lambda line: None) if args.quiet else None
    signal.signal(signal.SIGTERM, _terminate)  # `kill PID` retracts the probe like Ctrl-C
    try:
        with robot:
            result = run_scan(robot, bo_, scorer, args.out, seed=args.seed, resume=args.resume,
                              header=header, status=status)
    except RunLogError as e:
        print(f"jaxus scan: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (SafetyError, RobotError) as e:
        print(f"jaxus scan: stopped: {e}. Every observation so far is in {log}; continue with the "
              f"same command and --resume.", file=sys.stderr)
        return EXIT_ROBOT_FAULT
    except KeyboardInterrupt:
        print(f"jaxus scan: interrupted; probe retracted. Observations so far are in {log}; "
              f"continue with --resume.", file=sys.stderr)
        return 130
    best = result.best
    if best is None:
        print(f"no finite quality in {len(result.records)} evaluations; log: {result.log}")
    else:
        print(f"best quality {best['quality']:.4f} at evaluation {best['step'] + 1} of "
              f"{len(result.records)}: pose {[round(v, 5) for v in best['pose_sent']]}, measured "
              f"force {best['force']:.2f} N")
        if best.get("image"):
            print(f"best image: {result.out / 'best.png'}")
    print(f"log: {result.log}\nreport: {result.report}")
    return 0
