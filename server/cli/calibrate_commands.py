"""`vmc calibrate cameras`: eye-to-hand calibration of the cameras with a ChArUco board in the gripper.

It runs on the simulated station with the board on the hand (the scenario's cameras and arm); a real rig plugs its
arm and cameras into the same `sim.calibration.session.CalibrationRig` interface.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from server.cli.common import add_group, add_verb, settings_from
from server.errors import InvalidInputError
from server.settings import Settings


def calibration_path(args: argparse.Namespace, settings: Settings) -> Path:
    """Where the file goes: `--out`, else VMC_CALIBRATION_FILE, else calibration.yaml in the data folder."""
    if args.out is not None:
        return Path(args.out)
    return settings.resolved_calibration_file


def _scenario(args: argparse.Namespace) -> Any:
    from sim.scenario import ScenarioError, load_scenario, scenario_for_task

    if args.scenario is None:
        return scenario_for_task("reach_t")
    try:
        return load_scenario(args.scenario)
    except ScenarioError as exc:
        raise InvalidInputError("--scenario", str(exc)) from None


def _summary(results: list[Any], rig: Any) -> dict[str, Any]:
    """Per camera: views, residuals and, the simulation knowing the truth, the errors of X_WC and X_EB."""
    from sim.calibration.session import pose_error

    cameras: dict[str, Any] = {}
    for r in results:
        error_mm, error_deg = pose_error(r.fit.X_WC, rig.true_X_WC(r.name))
        board_mm, board_deg = pose_error(r.fit.X_EB, rig.true_X_EB())
        cameras[r.name] = {
            "views": r.calibration.views.model_dump(),
            "residuals": r.calibration.residuals.model_dump(),
            "X_WC_error_mm": round(error_mm, 3),
            "X_WC_error_deg": round(error_deg, 4),
            "X_EB_error_mm": round(board_mm, 3),
            "X_EB_error_deg": round(board_deg, 4),
        }
    return cameras


def cmd_calibrate_cameras(args: argparse.Namespace) -> int:
    """Drive the hand through `--views` poses per camera, calibrate each, write the file, print a JSON summary."""
    from sim.calibration.calibration_file import write_calibration
    from sim.calibration.hand_eye import MIN_VIEWS, CalibrationError
    from sim.calibration.session import calibrate_cameras, calibration_file
    from sim.calibration.sim_rig import SimCalibrationRig

    if args.views < MIN_VIEWS + 1:
        raise InvalidInputError("--views", f"needs at least {MIN_VIEWS + 1} (fit on {MIN_VIEWS}, hold one out)")
    settings = settings_from(args)
    out = calibration_path(args, settings)
    if out.exists() and not args.force:
        raise InvalidInputError("--out", f"{out} exists; pass --force to replace it (it holds a calibration)")
    rig = SimCalibrationRig(_scenario(args))
    known = [c.name for c in rig.cameras()]
    unknown = [name for name in args.camera or [] if name not in known]
    if unknown:
        raise InvalidInputError("--camera", f"unknown camera {', '.join(unknown)}; the scenario has {', '.join(known)}")
    try:
        results = calibrate_cameras(rig, args.camera, args.views, args.seed)
    except CalibrationError as exc:
        raise InvalidInputError("calibration", str(exc)) from None
    write_calibration(out, calibration_file(results), overwrite=args.force)
    print(json.dumps({"file": str(out), "cameras": _summary(results, rig)}))
    return 0


def register(sub: Any) -> None:
    group = add_group(sub, "calibrate", "camera calibration (eye-to-hand, a ChArUco board in the gripper)")
    help_ = (
        "calibrate the cameras on the simulated station: drive the board through hand poses, write K, distortion "
        "and X_WC per camera with held-out residuals, print a JSON summary with the errors against the truth"
    )
    p = add_verb(group, "cameras", cmd_calibrate_cameras, help_)
    p.add_argument(
        "--views", type=int, default=12, metavar="N", help="views per camera, a quarter held out (default 12)"
    )
    p.add_argument("--out", type=Path, help="calibration file (default VMC_CALIBRATION_FILE, else calibration.yaml)")
    p.add_argument("--force", action="store_true", help="replace an existing calibration file")
    p.add_argument("--camera", action="append", metavar="NAME", help="calibrate only this camera (repeatable)")
    p.add_argument("--scenario", type=Path, help="scenario YAML of the cameras and arm (default: the reach_t task's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the hand poses (default 0)")
