"""The `colonypick camera` command group: `calibrate` (intrinsics) and `handeye` (pose)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from colonypick.services.common.exitcodes import ExitCode
from colonypick.services.common.output import print_json

logger = logging.getLogger(__name__)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """`colonypick camera calibrate --images DIR --pattern 9x6 --square-mm 25 --out FILE`."""
    from colonypick.services.camera.calibrate import (
        CalibrationError,
        calibrate_images,
        parse_pattern,
        read_images,
        save_intrinsics,
    )

    try:
        pattern = parse_pattern(args.pattern)
        images = read_images(args.images)
        if not images:
            raise CalibrationError(f"no images in {args.images}")
        res = calibrate_images(images, pattern, args.square_mm / 1000.0, min_views=args.min_views)
    except (CalibrationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    save_intrinsics(res.intrinsics, args.out)
    i = res.intrinsics
    figures = {
        "fx": i.fx,
        "fy": i.fy,
        "cx": i.cx,
        "cy": i.cy,
        "dist": i.dist,
        "width": i.width,
        "height": i.height,
        "rms_px": res.rms_px,
        "views_used": len(res.used),
        "views_rejected": len(res.rejected),
        "out": str(args.out),
    }
    if args.json:
        print_json(figures)
    else:
        print(
            f"calibrated from {len(res.used)} views ({len(res.rejected)} without a board): "
            f"fx={i.fx:.2f} fy={i.fy:.2f} cx={i.cx:.2f} cy={i.cy:.2f} "
            f"dist={[round(d, 5) for d in i.dist]} rms={res.rms_px:.3f} px -> {args.out}"
        )
    return ExitCode.OK


def _camera_pose_from_joints(args: argparse.Namespace, joints: dict[str, float]) -> Any:
    """base_T_camera (4, 4) from ik/fk at `joints`, over the bus."""
    import numpy as np

    from colonypick.schemas.ik import FKReply, FKRequest
    from colonypick.schemas.keys import Keys
    from colonypick.services.common import bus
    from colonypick.services.common.args import bus_config

    cfg = bus_config(args)
    with bus.open_session(cfg) as session:
        reply = bus.call(
            session,
            Keys(cfg.station).ik_fk,
            FKRequest(joints=joints, links=[args.link]),
            FKReply,
            timeout_s=5.0,
        )
    return np.asarray(reply.poses[args.link].matrix, dtype=np.float64)


def cmd_handeye(args: argparse.Namespace) -> int:
    """`colonypick camera handeye`: the camera pose error from a board at a known place."""
    import cv2
    import numpy as np

    from colonypick.services.camera.calibrate import (
        CalibrationError,
        hand_eye_from_board,
        load_intrinsics,
        parse_pattern,
    )
    from colonypick.services.common import bus
    from colonypick.services.common.geometry import PinholeCamera, make_pose, rot_z

    try:
        pattern = parse_pattern(args.pattern)
        cam = PinholeCamera.from_intrinsics(load_intrinsics(args.intrinsics))
        img = cv2.imread(args.image, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"cannot read image {args.image}")
        if args.camera_pose:
            pose = np.asarray(json.loads(Path(args.camera_pose).read_text()), dtype=np.float64)
            if pose.shape != (4, 4):
                raise CalibrationError("--camera-pose must hold a 4x4 matrix")
        elif args.joints:
            joints = json.loads(args.joints)
            pose = _camera_pose_from_joints(args, {str(k): float(v) for k, v in joints.items()})
        else:
            raise CalibrationError("give --camera-pose FILE or --joints JSON")
        origin = [float(v) for v in args.board_origin.split(",")]
        if len(origin) != 3:
            raise CalibrationError("--board-origin is x,y,z in metres")
        board = make_pose(rot_z(args.board_yaw), origin)
        gray = np.asarray(img, dtype=np.uint8)
        res = hand_eye_from_board(cam, pose, gray, pattern, args.square_mm / 1000.0, board)
    except (CalibrationError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    except bus.CallError as exc:
        print(f"error: ik/fk: {exc}", file=sys.stderr)
        return ExitCode.NO_REPLY
    Path(args.out).write_text(json.dumps(res.correction.to_dict(), indent=2))
    figures = {
        "error_before_mm": res.error_before_m * 1000.0,
        "error_after_mm": res.error_after_m * 1000.0,
        "corners": res.corners,
        "offset_m": list(res.correction.offset_m),
        "rotvec_rad": list(res.correction.rotvec_rad),
        "out": str(args.out),
    }
    if args.json:
        print_json(figures)
    else:
        print(
            f"hand-eye: {res.corners} corners, error {res.error_before_m * 1000:.2f} mm -> "
            f"{res.error_after_m * 1000:.3f} mm after correction; written to {args.out}"
        )
    return ExitCode.OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `camera` command group."""
    p = subparsers.add_parser("camera", help="camera tools (calibration)")
    sub = p.add_subparsers(dest="camera_command", metavar="COMMAND", required=True)
    c = sub.add_parser("calibrate", help="intrinsics from checkerboard photos")
    c.add_argument("--images", required=True, help="folder of checkerboard photos")
    c.add_argument("--pattern", default="9x6", help="inner corners, columns x rows (default 9x6)")
    c.add_argument("--square-mm", type=float, default=25.0, help="square side [mm] (default 25)")
    c.add_argument("--out", required=True, help="intrinsics file to write (.json or .yaml)")
    c.add_argument("--min-views", type=int, default=5, help="fewest usable views (default 5)")
    c.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    c.set_defaults(func=cmd_calibrate)
    h = sub.add_parser(
        "handeye",
        help="camera pose correction from a checkerboard at a known place (hand-eye)",
        description="Photograph a checkerboard lying at a known place with the arm at known "
        "joints; the camera pose from FK is corrected so the board's corners back-project onto "
        "their true positions. The correction (HandEyeCorrection JSON) goes in the "
        "orchestrator's `hand_eye` setting.",
    )
    h.add_argument("--image", required=True, help="the photo of the board")
    h.add_argument("--intrinsics", required=True, help="intrinsics file from `camera calibrate`")
    h.add_argument("--camera-pose", default=None, help="JSON 4x4 base_T_camera of the photo")
    h.add_argument("--joints", default=None, help="JSON joints of the photo (asks ik/fk)")
    h.add_argument("--link", default="camera_optical", help="camera link for ik/fk")
    h.add_argument(
        "--board-origin", required=True, help="x,y,z [m] in base of the board's first inner corner"
    )
    h.add_argument("--board-yaw", type=float, default=0.0, help="board x axis from base x [rad]")
    h.add_argument("--pattern", default="9x6", help="inner corners, columns x rows")
    h.add_argument("--square-mm", type=float, default=10.0, help="square side [mm]")
    h.add_argument("--out", required=True, help="correction JSON to write")
    h.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    h.set_defaults(func=cmd_handeye)
