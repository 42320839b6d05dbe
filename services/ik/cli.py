r"""``colonypick ik dataset|train|eval|solve``.

Examples::

    colonypick ik dataset --urdf robots/reference_arm.urdf --tip syringe_tip --out data/ref.npz
    colonypick ik train --urdf robots/reference_arm.urdf --tip syringe_tip \\
        --out services/ik/models/reference_arm
    colonypick ik eval --model services/ik/models/reference_arm --json
    colonypick ik solve 0.18 0 0.01 --down

Heavy packages (torch, pytorch-kinematics) are imported inside the commands.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

from colonypick.services.common.exitcodes import USAGE, ExitCode
from colonypick.services.common.output import print_json

log = logging.getLogger(__name__)


def _default_model() -> str:
    from colonypick.services.ik.config import DEFAULT_MODEL

    return str(DEFAULT_MODEL)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``ik`` command group."""
    ik = subparsers.add_parser("ik", help="learned inverse kinematics of any URDF arm")
    sub = ik.add_subparsers(dest="ik_command", metavar="COMMAND", required=True)

    p = sub.add_parser("dataset", help="sample joints within the limits, FK gives the tip")
    p.add_argument("--urdf", required=True, help="URDF file")
    p.add_argument("--tip", required=True, help="tip link name")
    p.add_argument("--n", type=int, default=10_000, help="number of samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device for FK (cpu, cuda)")
    p.add_argument("--out", required=True, help="output .npz")
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("train", help="train the MDN (--recipe paper: the paper's own)")
    p.add_argument("--urdf", required=True, help="URDF file")
    p.add_argument("--tip", required=True, help="tip link name")
    p.add_argument("--out", required=True, help="model folder to write")
    p.add_argument("--dataset", default=None, help="dataset .npz (default: sample --n fresh)")
    p.add_argument(
        "--recipe", choices=["default", "paper"], default="default",
        help="default: position + tool pitch as inputs; paper: the paper's recipe (position only)",
    )
    p.add_argument("--n", type=int, default=None, help="samples when making the dataset")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--k", type=int, default=None, help="number of Gaussians")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON last")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="accuracy, rejection and speed on fresh targets")
    p.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    p.add_argument("--n", type=int, default=1000, help="number of reachable targets")
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--tolerance", type=float, default=1e-4, help="tolerance [m]")
    p.add_argument("--save", action="store_true", help="write eval.json into the model folder")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("solve", help="joints for one target point (metres, base frame)")
    p.add_argument("x", type=float)
    p.add_argument("y", type=float)
    p.add_argument("z", type=float)
    p.add_argument("--model", default=None, help="model folder (default: the shipped one)")
    p.add_argument("--tolerance", type=float, default=1e-4, help="tolerance [m]")
    p.add_argument("--down", action="store_true", help="tool axis pointing down")
    p.add_argument("--down-tolerance", type=float, default=0.035, help="[rad]")
    p.add_argument("--near", default=None, help="current chain joints, comma-separated [rad]")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    p.set_defaults(func=cmd_solve)


def _one_thread(device: str) -> None:
    # A 3x128 MLP on batches of 256 is fastest on one CPU thread: more threads only add overhead
    # (and steal the cores of the other services on a Jetson).
    import torch

    if device == "cpu":
        torch.set_num_threads(1)


def cmd_dataset(args: argparse.Namespace) -> int:
    """Write a dataset file."""
    from colonypick.services.ik.dataset import make_dataset
    from colonypick.services.ik.kinematics import Kinematics, KinematicsError

    try:
        kin = Kinematics.from_file(args.urdf, args.tip)
        ds = make_dataset(kin, args.n, seed=args.seed, device=args.device)
    except KinematicsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    path = ds.save(args.out)
    print(f"wrote {len(ds)} samples of {kin.robot_name}/{kin.tip_link} ({kin.n} joints) to {path}")
    return ExitCode.OK


def cmd_train(args: argparse.Namespace) -> int:
    """Train and write a model folder."""
    from dataclasses import replace

    from colonypick.services.ik.dataset import IKDataset
    from colonypick.services.ik.kinematics import Kinematics, KinematicsError
    from colonypick.services.ik.train import RECIPES, train_mdn

    _one_thread(args.device)
    recipe = RECIPES[args.recipe]()
    for arg, name in [
        ("n", "n_samples"), ("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"),
        ("k", "k"), ("seed", "seed"),
    ]:
        value = getattr(args, arg)
        if value is not None:
            recipe = replace(recipe, **{name: value})
    try:
        kin = Kinematics.from_file(args.urdf, args.tip)
        ds = IKDataset.load(args.dataset) if args.dataset else None
        metrics = train_mdn(
            kin, args.out, recipe, dataset=ds, device=args.device,
            progress=not args.no_progress and sys.stderr.isatty(),
        )
    except KinematicsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    print(
        f"trained {kin.robot_name}/{kin.tip_link} in {metrics['train_wall_s']:.1f} s: raw MDN "
        f"median error {metrics['raw_error_mm_median']:.2f} mm; wrote {args.out}"
    )
    if args.json:
        print_json(metrics)
    return ExitCode.OK


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate a model folder."""
    from pathlib import Path

    from colonypick.services.ik.evaluate import evaluate
    from colonypick.services.ik.kinematics import KinematicsError
    from colonypick.services.ik.solver import IKSolver, SolveOptions

    model = args.model or _default_model()
    try:
        solver = IKSolver.load(model)
    except KinematicsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    figures = evaluate(
        solver, n=args.n, seed=args.seed, options=SolveOptions(tolerance_m=args.tolerance)
    )
    if args.save:
        keys = [
            "success_rate_0_1mm", "raw_error_mm_median", "error_mm_median", "latency_ms_median",
            "throughput_per_s", "unreachable_rejected_rate", "path_max_joint_step_deg",
            "down_success_rate_0_1mm", "down_raw_error_mm_median",
        ]
        (Path(model) / "eval.json").write_text(
            json.dumps({k: figures[k] for k in keys}, indent=2) + "\n"
        )
    for key, value in figures.items():
        print(f"{key:28s} {_fmt(value)}")
    if args.json:
        print_json(figures)
    return ExitCode.OK


def _fmt(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def cmd_solve(args: argparse.Namespace) -> int:
    """Solve one target locally (no bus); exit 1 when unreachable."""
    import numpy as np

    from colonypick.services.ik.kinematics import KinematicsError
    from colonypick.services.ik.solver import IKSolver, SolveOptions

    try:
        solver = IKSolver.load(args.model or _default_model())
        near = None
        if args.near:
            near = np.array([float(v) for v in args.near.split(",")])
        opt = SolveOptions(
            tolerance_m=args.tolerance, approach=args.down,
            approach_tolerance_rad=args.down_tolerance, near=near,
        )
        res = solver.solve(np.array([[args.x, args.y, args.z]]), opt)
    except (KinematicsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    kin = solver.kin
    answer: dict[str, Any] = {
        "ok": bool(res.ok[0]),
        "joints": {n: float(v) for n, v in zip(kin.chain_names, res.joints[0], strict=True)},
        "reached": [float(v) for v in res.reached[0]],
        "error_m": float(res.error_m[0]),
        "raw_error_m": float(res.raw_error_m[0]),
        "mode": int(res.mode[0]),
    }
    if res.approach_error_rad is not None:
        answer["approach_error_rad"] = float(res.approach_error_rad[0])
    if args.json:
        print_json(answer)
    elif answer["ok"]:
        for n, v in answer["joints"].items():
            print(f"{n:20s} {v:+.5f} rad  ({np.degrees(v):+7.2f} deg)")
        print(f"reached error {answer['error_m'] * 1e3:.4f} mm (mode {answer['mode']})")
    else:
        print(
            f"unreachable: closest {answer['error_m'] * 1e3:.3f} mm, tolerance "
            f"{args.tolerance * 1e3:.3f} mm",
            file=sys.stderr,
        )
    return ExitCode.OK if answer["ok"] else ExitCode.ERROR
