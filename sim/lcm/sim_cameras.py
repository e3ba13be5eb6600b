"""RGB-D cameras for the simulated drivers: the scenario's cameras render the robot as the drivers' statuses report
it, with the task's object where the operator would have put it, and publish each frame as realsense2-lcm-driver
does (`vmc robot sim-cameras`). Like the real camera driver it is a process of its own beside the arm's driver: it
only listens to the bus.

The object is drawn, not simulated: it stays where it was placed (pushing it is the real world's job).
"""

from __future__ import annotations

import threading
import time

import numpy as np
from drake import lcmt_iiwa_status, lcmt_schunk_wsg_status
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules
from sim.lcm.image_messages import camera_channel, encode_rgbd
from sim.scenario import Scenario
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig


class SimulatedRgbdCameras:
    """`step()` takes in the newest statuses and publishes one frame per camera (once a status has come)."""

    def __init__(self, lcm: DrakeLcm, scenario: Scenario, config: ObjectConfig, suffix: str = "") -> None:
        if not scenario.cameras:
            raise ValueError("the scenario has no cameras to simulate")
        self.lcm = lcm
        self._sim = StationSim(scenario.model_copy(update={"render": True, "render_labels": False}))
        self._sim.reset(config)
        st = self._sim.station
        self._plant, self._iiwa, self._wsg = st.plant, st.iiwa, st.wsg
        self._context = st.plant.GetMyMutableContextFromRoot(self._sim.context)
        self.channels = {cam.name: camera_channel(cam.name) for cam in scenario.cameras}
        self._q: np.ndarray | None = None
        self._utime = 0
        self._width_m = scenario.initial_gripper_width_m
        self.published = 0
        lcm.Subscribe(rules.channel(rules.STATUS_CHANNEL, suffix), self._take_arm)
        lcm.Subscribe(rules.channel(rules.WSG_STATUS_CHANNEL, suffix), self._take_gripper)

    def _take_arm(self, data: bytes) -> None:
        status = lcmt_iiwa_status.decode(data)
        self._q, self._utime = np.asarray(status.joint_position_measured, float), int(status.utime)

    def _take_gripper(self, data: bytes) -> None:
        self._width_m = float(lcmt_schunk_wsg_status.decode(data).actual_position_mm) / 1000.0

    def step(self) -> bool:
        """Render and publish every camera at the newest statuses; False while no arm status has come."""
        self.lcm.HandleSubscriptions(0)
        if self._q is None:
            return False
        self._plant.SetPositions(self._context, self._iiwa, self._q)
        half = self._width_m / 2.0
        self._plant.SetPositions(self._context, self._wsg, np.array([half, half]))
        for name, frame in self._sim.observe(render=True).cameras.items():
            self.lcm.Publish(self.channels[name], encode_rgbd(frame.rgb, frame.depth_mm, self._utime, self.published))
        self.published += 1
        return True

    def run(self, stop: threading.Event, rate_hz: float) -> None:
        """Publish at `rate_hz` (or as fast as rendering allows) until `stop` is set."""
        period = 1.0 / rate_hz
        next_at = time.monotonic()
        while not stop.is_set():
            self.step()
            next_at = max(next_at + period, time.monotonic())
            stop.wait(max(0.0, next_at - time.monotonic()))
            self.lcm.HandleSubscriptions(0)

    def close(self) -> None:
        self._sim.close()
