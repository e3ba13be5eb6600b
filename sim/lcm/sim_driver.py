"""A Drake simulation of the iiwa behind the LCM interface of Drake's iiwa driver, behaving as the driver does.

It publishes `lcmt_iiwa_status` every 5 ms of its clock, holds the newest `lcmt_iiwa_command` (the position it had
when it started until one comes), clamps commands 1 degree inside the joint limits, and aborts, as the real driver
process exits, on a command within 0.25 s of its first status, on a command that jumps further than the arm can
move in one cycle, and on an external torque beyond the driver's limits. Tests can stall its status and make it
report an external torque. The arm is the project's iiwa model under its own joint PD control (desired state driven:
the held position and its change over the last cycle, as the robot's own interpolator tracks it; gravity off as in
the station), stepped by Drake's discrete solver.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from drake import lcmt_iiwa_command, lcmt_iiwa_status
from pydrake.lcm import DrakeLcm
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from sim.lcm import driver_rules as rules
from sim.lcm.sim_wsg import SimulatedWsgDriver
from sim.models import model_path


class SimulatedIiwaDriver:
    """The driver and its arm, stepped one 5 ms cycle at a time (`step`) or paced in real time (`run`)."""

    def __init__(
        self,
        lcm: DrakeLcm,
        q0: np.ndarray,
        suffix: str = "",
        physics_step_s: float = rules.STATUS_PERIOD_S,
    ) -> None:
        self.lcm = lcm
        self.status_channel = rules.channel(rules.STATUS_CHANNEL, suffix)
        builder = DiagramBuilder()
        config = MultibodyPlantConfig(time_step=physics_step_s, discrete_contact_approximation="sap")
        plant, _ = AddMultibodyPlant(config, builder)
        (self._iiwa,) = Parser(plant).AddModels(str(model_path("iiwa14")))
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", self._iiwa))
        plant.set_gravity_enabled(self._iiwa, False)
        plant.Finalize()
        self._plant = plant
        self._simulator = Simulator(builder.Build())
        root = self._simulator.get_mutable_context()
        self._context = plant.GetMyMutableContextFromRoot(root)
        plant.SetPositions(self._context, self._iiwa, np.asarray(q0, float))
        self._desired = plant.get_desired_state_input_port(self._iiwa)
        self._held = rules.clamp_to_limits(q0)  # what it holds: the start, then the newest command
        self._held_velocity = np.zeros(rules.JOINTS)  # the held position's change over the last cycle
        self._desired.FixValue(self._context, np.concatenate([self._held, self._held_velocity]))
        self._simulator.Initialize()
        self._inbox: list[bytes] = []
        lcm.Subscribe(rules.channel(rules.COMMAND_CHANNEL, suffix), self._inbox.append)
        self.time_s = 0.0
        self.first_status_s: float | None = None
        self.aborted: str | None = None  # why the driver stopped, as the real one prints before it exits
        self._stalled_until = -1.0
        self._external_torque = np.zeros(rules.JOINTS)

    @property
    def q(self) -> np.ndarray:
        return np.asarray(self._plant.GetPositions(self._context, self._iiwa), float)

    def stall(self, seconds: float) -> None:
        """Publish no status for `seconds` of the driver's clock (a cable pulled, a driver hung)."""
        self._stalled_until = self.time_s + seconds

    def report_external_torque(self, torque_nm: np.ndarray) -> None:
        """What the joints' torque sensors report from now on (something pushing the arm)."""
        self._external_torque = np.asarray(torque_nm, float)

    def step(self) -> None:
        """One cycle: take the newest command, check it, move the arm 5 ms, publish the status."""
        if self.aborted is not None:
            return  # the process has exited: nothing is published any more
        self.lcm.HandleSubscriptions(0)
        self._held_velocity = np.zeros(rules.JOINTS)  # a cycle without a command holds still
        if self._inbox:
            self._take(lcmt_iiwa_command.decode(self._inbox[-1]))
            self._inbox.clear()
        if np.any(np.abs(self._external_torque) > rules.EXTERNAL_TORQUE_LIMITS_NM):
            self.aborted = "the robot is in an unsafe state: external torque beyond the driver's limit"
        if self.aborted is not None:
            return
        self._desired.FixValue(self._context, np.concatenate([self._held, self._held_velocity]))
        self.time_s += rules.STATUS_PERIOD_S
        self._simulator.AdvanceTo(self.time_s)
        if self.time_s >= self._stalled_until:
            self._publish()

    def _take(self, command: lcmt_iiwa_command) -> None:
        if self.first_status_s is None or self.time_s - self.first_status_s < rules.START_COMMAND_GUARD_S:
            self.aborted = "first command received within guard time"
            return
        q = np.asarray(command.joint_position, float)
        if q.shape != (rules.JOINTS,) or not np.all(np.isfinite(q)):
            self.aborted = f"command with {q.size} joint positions (or not finite)"
            return
        if np.any(np.abs(q - self._held) > rules.JOINT_VELOCITY_LIMITS_RAD_S * rules.STATUS_PERIOD_S):
            self.aborted = "commanded joint step beyond what the joint can move in one cycle"
            return
        held = rules.clamp_to_limits(q)
        self._held_velocity = (held - self._held) / rules.STATUS_PERIOD_S
        self._held = held

    def _publish(self) -> None:
        q, v = self.q, np.asarray(self._plant.GetVelocities(self._context, self._iiwa), float)
        status = lcmt_iiwa_status()
        status.utime = round(self.time_s * 1e6)
        status.num_joints = rules.JOINTS
        status.joint_position_measured = q.tolist()
        status.joint_velocity_estimated = v.tolist()
        status.joint_position_commanded = self._held.tolist()
        status.joint_position_ipo = [float("nan")] * rules.JOINTS
        status.joint_torque_measured = [0.0] * rules.JOINTS
        status.joint_torque_commanded = [0.0] * rules.JOINTS
        status.joint_torque_external = self._external_torque.tolist()
        self.lcm.Publish(self.status_channel, status.encode())
        if self.first_status_s is None:
            self.first_status_s = self.time_s

    def run(self, stop: threading.Event, gripper: SimulatedWsgDriver | None = None) -> None:
        """Step in real time until `stop` is set or the driver aborts (`vmc robot sim-driver`), and the gripper's
        driver, if given, once every 50 ms."""
        start = time.monotonic()
        per_gripper_cycle = round(rules.WSG_PERIOD_S / rules.STATUS_PERIOD_S)
        cycle = 0
        while not stop.is_set() and self.aborted is None:
            self.step()
            cycle += 1
            if gripper is not None and cycle % per_gripper_cycle == 0:
                gripper.step()
            wait = start + self.time_s - time.monotonic()
            if wait > 0:
                stop.wait(wait)
