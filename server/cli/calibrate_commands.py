"""`vmc calibrate cameras`: eye-to-hand calibration of the cameras with a ChArUco board in the gripper.

It runs on the simulated station with the board on the hand (the scenario's cameras and arm), or, with `--robot lcm`
(VMC_ROBOT), on the real arm and cameras behind their LCM drivers (`sim.calibration.lcm_rig`). A real rig's cameras
are those of `--guess FILE`, a file in the calibration file's format with each camera's intrinsics and distortion
as known and its X_WC roughly (a tape measure's), by serial (date, views and residuals may be left out); their
images come raw (distorted) from their `DRAKE_RGBD_CAMERA_IMAGES_<serial>` channels, or with `VMC_CAMERAS=realsense`
through pyrealsense2. The hand moves on straight
lines within the scenario's workspace and per-step limits, and every view waits for the arm to settle and for an
image sent after it did; the gripper is not commanded. With `--operator-poses` the operator moves the hand to each
suggested pose (teleop, `vmc robot jog`, the robot's hand guiding) and presses Enter, and the command commands nothing
(`sim.calibration.operator_rig`). Bad input (no guess, a guess that does not load, a camera it
lacks) is refused before anything connects; the summary has the residuals and how far each camera is from its
guess, there being no truth on a real rig.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import ExitStack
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


def _robot_summary(results: list[Any], rig: Any) -> dict[str, Any]:
    """Per camera: views, residuals and how far the calibration moved the camera from its guess."""
    from sim.calibration.session import pose_error

    guesses = {c.name: c.X_WC_guess for c in rig.cameras()}
    cameras: dict[str, Any] = {}
    for r in results:
        moved_mm, moved_deg = pose_error(r.fit.X_WC, guesses[r.name])
        cameras[r.name] = {
            "views": r.calibration.views.model_dump(),
            "residuals": r.calibration.residuals.model_dump(),
            "X_WC_from_guess_mm": round(moved_mm, 1),
            "X_WC_from_guess_deg": round(moved_deg, 2),
        }
    return cameras


def cmd_calibrate_cameras(args: argparse.Namespace) -> int:
    """Drive the hand through `--views` poses per camera, calibrate each, write the file, print a JSON summary."""
    from sim.calibration.calibration_file import write_calibration
    from sim.calibration.hand_eye import MIN_VIEWS, CalibrationError
    from sim.calibration.session import calibrate_cameras, calibration_file

    if args.views < MIN_VIEWS + 1:
        raise InvalidInputError("--views", f"needs at least {MIN_VIEWS + 1} (fit on {MIN_VIEWS}, hold one out)")
    settings = settings_from(args)
    out = calibration_path(args, settings)
    if out.exists() and not args.force:
        raise InvalidInputError("--out", f"{out} exists; pass --force to replace it (it holds a calibration)")
    if settings.robot == "lcm":
        return _calibrate_on_robot(args, settings, out)
    if args.guess is not None:
        raise InvalidInputError("--guess", "only with --robot lcm: the simulation knows its cameras")
    if args.operator_poses:
        raise InvalidInputError("--operator-poses", "only with --robot lcm: the simulation drives its own hand")
    from sim.calibration.sim_rig import SimCalibrationRig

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


def _calibrate_on_robot(args: argparse.Namespace, settings: Settings, out: Path) -> int:
    """The real arm and the guess file's cameras over LCM; an arm, driver or camera failure prints why, gives 1."""
    from pydrake.lcm import DrakeLcm

    from sim.calibration.calibration_file import CalibrationFileError, write_calibration
    from sim.calibration.hand_eye import CalibrationError
    from sim.calibration.lcm_rig import cameras_to_calibrate, load_guess
    from sim.calibration.session import calibrate_cameras, calibration_file
    from sim.lcm.iiwa_arm import ArmFault
    from sim.lcm.lcm_cameras import CameraFault
    from sim.realsense import RealSenseMissingError

    if args.guess is None:
        raise InvalidInputError(
            "--guess",
            "--robot lcm needs the cameras' intrinsics and rough poses: a file in the calibration file's format "
            "(K, distortion, width, height and X_WC per camera serial)",
        )
    if settings.resolved_cameras not in ("lcm", "realsense"):
        raise InvalidInputError(
            "VMC_CAMERAS",
            f"calibrating on the robot reads the cameras (lcm or realsense), not {settings.resolved_cameras}",
        )
    try:
        guess = load_guess(args.guess)
        cameras = cameras_to_calibrate(guess, args.camera)
    except CalibrationFileError as exc:
        raise InvalidInputError("--guess", str(exc)) from None
    except KeyError as exc:
        raise InvalidInputError("--camera", str(exc.args[0])) from None
    scenario = _scenario(args)
    names = [c.name for c in cameras]

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    if args.operator_poses:
        say(
            f"calibrating {', '.join(names)} with {args.views} views each on the arm at {settings.lcm_url}: move "
            "the hand with the board to each pose asked for (teleop, `vmc robot jog`, hand guiding); this command "
            "sends the arm nothing"
        )
    else:
        say(
            f"calibrating {', '.join(names)} with {args.views} views each on the arm at {settings.lcm_url}: the "
            "hand moves through the workspace with the board; keep clear (Ctrl-C stops it where it is)"
        )
    closing = ExitStack()
    try:
        lcm = DrakeLcm(settings.lcm_url)
        feed = _image_feed(settings, lcm, cameras, closing)
        ask = input if args.operator_poses else None
        rig = _open_rig(settings, lcm, scenario.controller, cameras, feed, say, ask)
        rig.start()
        results = calibrate_cameras(rig, names, args.views, args.seed)
    except CalibrationError as exc:
        raise InvalidInputError("calibration", str(exc)) from None
    except (TimeoutError, ArmFault, CameraFault, RealSenseMissingError) as exc:  # no driver, a fault, no SDK
        print(f"vmc: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vmc: stopped: the arm holds where it is; no file written", file=sys.stderr)
        return 130
    except EOFError:  # --operator-poses with its input closed
        print("vmc: stopped: no operator to answer (the input is closed); no file written", file=sys.stderr)
        return 1
    finally:
        closing.close()
    write_calibration(out, calibration_file(results), overwrite=args.force)
    print(json.dumps({"file": str(out), "robot": "lcm", "cameras": _robot_summary(results, rig)}))
    return 0


def _image_feed(settings: Settings, lcm: Any, cameras: list[Any], closing: ExitStack) -> Any:
    """The cameras' raw images as the settings read them: their channels on `lcm`, or pyrealsense2 (one stream per
    camera at its guess's size, closed by `closing`)."""
    from sim.calibration.image_feeds import LcmImageFeed, RealSenseImageFeed
    from sim.lcm.lcm_cameras import LcmCameras

    names = [c.name for c in cameras]
    if settings.resolved_cameras == "lcm":
        return LcmImageFeed(lcm, LcmCameras(lcm, names), names)
    from sim.realsense import RealSenseCameras

    streams = {}
    for camera in cameras:
        width, height = camera.size_px
        streams[camera.name] = RealSenseCameras([camera.name], width, height)
        closing.callback(streams[camera.name].close)
    return RealSenseImageFeed(streams)


def _open_rig(
    settings: Settings, lcm: Any, controller: Any, cameras: list[Any], feed: Any, say: Any, ask: Any = None
) -> Any:
    """The calibration rig of the arm on `lcm` and the cameras `cameras` (raw images from `feed`); with `ask` (the
    operator's answers), one whose hand poses the operator makes."""
    from sim.calibration.lcm_rig import LcmCalibrationRig
    from sim.calibration.operator_rig import OperatorPosedRig
    from sim.lcm.iiwa_arm import IiwaArm

    arm = IiwaArm(lcm, settings.iiwa_speed_fraction, settings.lcm_channel_suffix)
    if ask is not None:
        return OperatorPosedRig(lcm, arm, feed, cameras, ask, controller, say=say)
    return LcmCalibrationRig(lcm, arm, feed, cameras, controller, say=say)


def register(sub: Any) -> None:
    group = add_group(sub, "calibrate", "camera calibration (eye-to-hand, a ChArUco board in the gripper)")
    help_ = (
        "calibrate the cameras on the simulated station (or, with --robot lcm and --guess, the real rig's): drive "
        "the board through hand poses, write K, distortion and X_WC per camera with held-out residuals, print a "
        "JSON summary (in the simulation with the errors against the truth)"
    )
    p = add_verb(group, "cameras", cmd_calibrate_cameras, help_)
    p.add_argument(
        "--views", type=int, default=12, metavar="N", help="views per camera, a quarter held out (default 12)"
    )
    p.add_argument("--out", type=Path, help="calibration file (default VMC_CALIBRATION_FILE, else calibration.yaml)")
    p.add_argument("--force", action="store_true", help="replace an existing calibration file")
    p.add_argument("--camera", action="append", metavar="NAME", help="calibrate only this camera (repeatable)")
    p.add_argument(
        "--scenario",
        type=Path,
        help="scenario YAML of the cameras and arm (default: the reach_t task's); on the robot: its workspace, clamps",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the hand poses (default 0)")
    robot_help = "the simulated station, or the real arm over LCM (VMC_ROBOT, default sim)"
    p.add_argument("--robot", choices=["sim", "lcm"], help=robot_help)
    p.add_argument(
        "--guess",
        type=Path,
        metavar="FILE",
        help="with --robot lcm: the cameras (by serial) with K, distortion, size and a rough X_WC, in the "
        "calibration file's format",
    )
    p.add_argument("--lcm-url", help="with --robot lcm: the drivers' LCM URL (VMC_LCM_URL)")
    p.add_argument(
        "--operator-poses",
        action="store_true",
        help="with --robot lcm: the operator moves the hand to each suggested pose and presses Enter (s skips); "
        "the command only listens and never commands the arm",
    )
