"""`vmc robot sim-driver | sim-cameras | jog`: the arm's, gripper's and cameras' LCM link without a robot (simulated
Drake iiwa and WSG drivers, RGB-D cameras rendering what they report), and a first check of a real one."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
from typing import Any

import numpy as np

from server.cli.common import add_group, add_verb, settings_from
from server.supervisor import settings_env


def cmd_robot_sim_driver(args: argparse.Namespace) -> int:
    """Run the simulated driver on the configured LCM bus until SIGINT / SIGTERM, or until it aborts as the real
    driver would; prints one JSON line when it stops."""
    from pydrake.lcm import DrakeLcm

    from sim.lcm.sim_driver import SimulatedIiwaDriver
    from sim.lcm.sim_wsg import SimulatedWsgDriver
    from sim.scenario import Scenario

    settings = settings_from(args)
    lcm = DrakeLcm(settings.lcm_url)
    q0 = np.deg2rad(Scenario.model_fields["q0_deg"].default)  # the station's home configuration
    driver = SimulatedIiwaDriver(lcm, q0, suffix=settings.lcm_channel_suffix)
    gripper = SimulatedWsgDriver(lcm, suffix=settings.lcm_channel_suffix)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    channels = {"status_channel": driver.status_channel, "gripper_status_channel": gripper.status_channel}
    cameras = _start_sim_cameras(args, settings) if args.cameras else None
    print(json.dumps({"driver": "sim", "lcm_url": settings.lcm_url, "cameras": args.cameras, **channels}), flush=True)
    try:
        driver.run(stop, gripper)
    finally:
        if cameras is not None:
            cameras.terminate()
            cameras.wait(timeout=30)
    print(json.dumps({"stopped_at_s": round(driver.time_s, 3), "aborted": driver.aborted}), flush=True)
    return 0 if driver.aborted is None else 1


def _start_sim_cameras(args: argparse.Namespace, settings: Any) -> subprocess.Popen[bytes]:
    """`vmc robot sim-cameras` beside the driver, as the camera driver runs beside the arm's (rendering must not
    hold up the 5 ms status)."""
    command = [sys.executable, "-m", "server.cli", "robot", "sim-cameras", "--lcm-url", settings.lcm_url]
    command += ["--task", args.task] + (["--resolution", args.resolution] if args.resolution else [])
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, env=settings_env(settings))


def cmd_robot_sim_cameras(args: argparse.Namespace) -> int:
    """Publish the task's cameras, drawing the robot as the drivers' statuses report it, as realsense2-lcm-driver
    publishes its images, until SIGINT / SIGTERM; prints one JSON line when it starts and one when it stops."""
    from pydrake.lcm import DrakeLcm

    from server.errors import InvalidInputError
    from sim.lcm.sim_cameras import SimulatedRgbdCameras
    from sim.scenario import scenario_for_task
    from sim.task_runtime import ObjectConfig

    settings = settings_from(args)
    width, height = settings.teleop_resolution if args.resolution is None else _size(args.resolution)
    if not 0 < args.rate <= 30:
        raise InvalidInputError("--rate", f"frames per second in (0, 30], got {args.rate}")
    try:
        scenario = scenario_for_task(args.task, render=True, render_labels=False).with_resolution(width, height)
    except ValueError as exc:
        raise InvalidInputError("--task", str(exc)) from None
    lcm = DrakeLcm(settings.lcm_url)
    cameras = SimulatedRgbdCameras(lcm, scenario, ObjectConfig(args.x, args.y, args.yaw), settings.lcm_channel_suffix)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(json.dumps({"cameras": "sim", "lcm_url": settings.lcm_url, "channels": cameras.channels}), flush=True)
    try:
        cameras.run(stop, args.rate)
    finally:
        cameras.close()
    print(json.dumps({"frames": cameras.published}), flush=True)
    return 0


def _size(text: str) -> tuple[int, int]:
    from server.errors import InvalidInputError

    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InvalidInputError("--resolution", f"WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise InvalidInputError("--resolution", f"sizes in 16..4096, got {text!r}")
    return width, height


def _pose(X: Any) -> dict[str, list[float]]:
    from pydrake.math import RollPitchYaw

    rpy = np.rad2deg(RollPitchYaw(X.rotation()).vector())
    return {"xyz_m": [round(float(v), 5) for v in X.translation()], "rpy_deg": [round(float(v), 3) for v in rpy]}


def cmd_robot_jog(args: argparse.Namespace) -> int:
    """Move the hand by a small, checked offset through the configured arm, then open or close the gripper if asked;
    print the hand pose (and the fingers' opening) before and after."""
    from pydrake.lcm import DrakeLcm

    from server.errors import InvalidInputError
    from sim.lcm.jog import check_offset

    dp_W = np.array([args.dx, args.dy, args.dz])
    try:
        check_offset(dp_W, args.dyaw)
    except ValueError as exc:
        raise InvalidInputError("--dx/--dy/--dz/--dyaw", str(exc)) from None
    settings = settings_from(args)
    lcm = DrakeLcm(settings.lcm_url)
    report: dict[str, Any] = {}
    if np.any(dp_W != 0.0) or args.dyaw != 0.0 or args.grip is None:
        report.update(_jog_hand(lcm, settings, dp_W, args.dyaw))
    if args.grip is not None:
        report["gripper"] = _jog_gripper(lcm, settings, args.grip)
    print(json.dumps(report))
    return 0


def _jog_hand(lcm: Any, settings: Any, dp_W: np.ndarray, dyaw_deg: float) -> dict[str, Any]:
    from sim.lcm.hand_kinematics import HandKinematics
    from sim.lcm.iiwa_arm import IiwaArm
    from sim.lcm.jog import jog

    arm = IiwaArm(lcm, settings.iiwa_speed_fraction, settings.lcm_channel_suffix)
    moved = jog(lcm, arm, HandKinematics(), dp_W, dyaw_deg)
    miss = np.asarray(moved.after.translation(), float) - np.asarray(moved.target.translation(), float)
    error_mm = 1000 * float(np.linalg.norm(miss))
    report = {"before": _pose(moved.before), "target": _pose(moved.target), "after": _pose(moved.after)}
    return {**report, "error_mm": round(error_mm, 2), "q_after_rad": moved.q_after.round(5).tolist()}


def _jog_gripper(lcm: Any, settings: Any, grip_to: str) -> dict[str, float]:
    from sim.lcm import driver_rules as rules
    from sim.lcm.jog import grip
    from sim.lcm.wsg_gripper import WsgGripper

    width_m = rules.WSG_STROKE_MM / 1000.0 if grip_to == "open" else 0.0
    done = grip(lcm, WsgGripper(lcm, settings.lcm_channel_suffix), width_m)
    mm = {"before_mm": done.before_m, "target_mm": done.target_m, "after_mm": done.after_m}
    return {**{k: round(1000 * v, 2) for k, v in mm.items()}, "force_n": round(done.force_n, 2)}


def register(sub: Any) -> None:
    group = add_group(sub, "robot", "the real arm over LCM (Drake's iiwa driver)")
    sim_help = "a simulated iiwa and WSG driver on VMC_LCM_URL (no robot needed)"
    p = add_verb(group, "sim-driver", cmd_robot_sim_driver, sim_help)
    p.add_argument("--lcm-url", help="LCM URL (VMC_LCM_URL, default Drake's udpm://239.255.76.67:7667?ttl=0)")
    p.add_argument("--cameras", action="store_true", help="also run `vmc robot sim-cameras` (its --task, --resolution)")
    p.add_argument("--task", default="push_plate", help="with --cameras: whose scene and cameras to draw")
    p.add_argument("--resolution", metavar="WxH", help="with --cameras: image size (default VMC_TELEOP_RESOLUTION)")
    cameras_help = "simulated RGB-D cameras on VMC_LCM_URL, drawing the robot as the drivers report it"
    p = add_verb(group, "sim-cameras", cmd_robot_sim_cameras, cameras_help)
    p.add_argument("--lcm-url", help="LCM URL (VMC_LCM_URL)")
    p.add_argument("--task", default="push_plate", help="whose scene and cameras to draw (default push_plate)")
    p.add_argument("--resolution", metavar="WxH", help="image size (default VMC_TELEOP_RESOLUTION)")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="frames per second (default 10)")
    p.add_argument("--x", type=float, default=0.0, metavar="M", help="the object's offset from its nominal x")
    p.add_argument("--y", type=float, default=0.0, metavar="M", help="the object's offset from its nominal y")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG", help="the object's yaw")
    jog_help = (
        "move the hand by a small offset (at most 0.1 m per axis, 20 degrees) and print its pose before and after"
    )
    p = add_verb(group, "jog", cmd_robot_jog, jog_help)
    p.add_argument("--lcm-url", help="LCM URL (VMC_LCM_URL)")
    for axis in ("x", "y", "z"):
        p.add_argument(f"--d{axis}", type=float, default=0.0, metavar="M", help=f"offset along world {axis} (metres)")
    p.add_argument("--dyaw", type=float, default=0.0, metavar="DEG", help="turn about world z (degrees)")
    fingers = p.add_mutually_exclusive_group()
    fingers.add_argument("--open", dest="grip", action="store_const", const="open", help="open the gripper fully")
    fingers.add_argument("--close", dest="grip", action="store_const", const="close", help="close the gripper")
