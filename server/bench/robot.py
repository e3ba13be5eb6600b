"""The robot's LCM link: the driver's status rate and jitter, command-to-status latency, and the control loop of the
station over LCM (`LcmStation`), against the simulated drivers (`--sim-driver`, a `vmc robot sim-driver` process
started for the run) or whatever drivers answer on VMC_LCM_URL.

On a real setup the arm moves: the latency phase swings joint 7 by `SWING_DEG` and back at the client's speed
fraction, the loop phase moves the hand `LOOP_REACH_M` along world x and back.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from server.settings import Settings

SWING_DEG = 3.0
UNSEEN_AFTER_S = 0.05  # ten driver cycles
LOOP_REACH_M = 0.02


@contextmanager
def _sim_driver(settings: Settings, start: bool) -> Iterator[None]:
    """A `vmc robot sim-driver` on the settings' bus for the duration (nothing when `start` is False)."""
    if not start:
        yield
        return
    command = [sys.executable, "-m", "server.cli", "robot", "sim-driver", "--lcm-url", settings.lcm_url]
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert driver.stdout is not None and driver.stderr is not None
        line = driver.stdout.readline()
        if not line.startswith("{"):
            raise RuntimeError(f"the simulated driver did not start: {driver.stderr.read()[-2000:]}")
        json.loads(line)  # it is up
        yield
    finally:
        driver.terminate()
        try:
            driver.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            driver.kill()
            driver.communicate()


def _ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    ordered = sorted(values)
    return {
        "p50_ms": round(1000 * statistics.median(ordered), 3),
        "p99_ms": round(1000 * ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))], 3),
        "max_ms": round(1000 * ordered[-1], 3),
    }


def _status_rate(lcm: Any, channel: str, seconds: float) -> dict[str, Any]:
    arrivals: list[float] = []
    end = time.monotonic() + seconds
    lcm.Subscribe(channel, lambda _data: arrivals.append(time.perf_counter()) if time.monotonic() < end else None)
    while time.monotonic() < end:
        lcm.HandleSubscriptions(5)
    intervals = [float(d) for d in np.diff(arrivals)]
    if not intervals:
        raise RuntimeError(f"no status on {channel} in {seconds:g} s: is a driver running on this bus?")
    return {"hz": round(len(intervals) / float(sum(intervals)), 2), "interval": _ms(intervals)}


def _latency(lcm: Any, arm: Any, seconds: float) -> dict[str, Any]:
    """Each command until the first status whose `joint_position_commanded` is it."""
    arm.wait_for_status(5.0)
    while arm.command(arm.measured) is None:  # past the driver's start guard
        lcm.HandleSubscriptions(5)
    home = np.asarray(arm.setpoint, float)
    latencies: list[float] = []
    unseen = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        phase = np.sin(2 * np.pi * (end - time.monotonic()) / seconds)
        target = home + np.deg2rad([0, 0, 0, 0, 0, 0, SWING_DEG * phase])
        sent_at, before = time.perf_counter(), arm.status_at
        sent = arm.command(target)
        while arm.status_at == before or not np.allclose(arm.status.joint_position_commanded, sent, atol=1e-9):
            if time.perf_counter() - sent_at > UNSEEN_AFTER_S:
                unseen += 1  # no status carried it: the driver never took it (or took a newer one first)
                break
            before = arm.status_at
            lcm.HandleSubscriptions(5)
        else:
            latencies.append(time.perf_counter() - sent_at)
    arm.command(home)
    return {"commands": len(latencies), "unseen": unseen, **_ms(latencies)}


def _loop(station: Any, steps: int) -> dict[str, Any]:
    from pydrake.math import RigidTransform

    start = station.start()
    compute: list[float] = []
    began = time.perf_counter()
    for k in range(steps):
        reach = LOOP_REACH_M * np.sin(np.pi * k / steps)
        t0 = time.perf_counter()
        goal = RigidTransform(start.X_WE.rotation(), start.X_WE.translation() + np.array([reach, 0.0, 0.0]))
        station.command_setpoint(goal, station.gripper_width())
        station.observe(render=False)
        compute.append(time.perf_counter() - t0)
        station.advance()
    elapsed = time.perf_counter() - began
    return {"steps": steps, "hz": round(steps / elapsed, 2), "compute": _ms(compute)}


def bench_robot(
    settings: Settings, seconds: float = 3.0, loop_steps: int = 50, sim_driver: bool = True
) -> dict[str, Any]:
    """Status rate and jitter (arm and gripper), command-to-status latency, and the station's control loop rate
    with the time it computes per step (clamps, IK, observation), all over `settings.lcm_url`."""
    from pydrake.lcm import DrakeLcm

    from server.bench.machine import reference_ms
    from sim.lcm import driver_rules as rules
    from sim.lcm.iiwa_arm import IiwaArm
    from sim.lcm.station import LcmStation
    from sim.lcm.wsg_gripper import WsgGripper
    from sim.scenario import scenario_for_task

    suffix = settings.lcm_channel_suffix
    with _sim_driver(settings, sim_driver):
        lcm = DrakeLcm(settings.lcm_url)
        arm_status = _status_rate(lcm, rules.channel(rules.STATUS_CHANNEL, suffix), seconds)
        gripper_status = _status_rate(lcm, rules.channel(rules.WSG_STATUS_CHANNEL, suffix), seconds)
        arm = IiwaArm(lcm, settings.iiwa_speed_fraction, suffix)
        latency = _latency(lcm, arm, seconds)
        station = LcmStation(scenario_for_task("reach_t", render=False), lcm, arm, WsgGripper(lcm, suffix))
        loop = _loop(station, loop_steps)
    return {
        "lcm_url": settings.lcm_url,
        "driver": "sim" if sim_driver else "external",
        "arm_status": arm_status,
        "gripper_status": gripper_status,
        "command_to_status": latency,
        "control_loop": {**loop, "target_hz": station.scenario.controller.control_rate_hz},
        "machine_reference_ms": reference_ms(),
    }
