"""The teleop tab for one client: task and reset, jog buttons and keys, gripper, push, recording, camera images."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np
import viser
from viser._messages import HotkeyKey

from server.viser_app.gui_input import set_value
from server.viser_app.recording import RecordingState
from server.viser_app.teleop import TeleopSession
from server.viser_app.teleop_snapshot import Snapshot
from sim.task_runtime import ObjectConfig

# (label, key, dx, dy, dz, dyaw sign). WASD, QE and the arrows move viser's camera, so the jog keys avoid them.
JOGS: list[tuple[str, str, float, float, float, float]] = [
    ("+x", "I", 1, 0, 0, 0),
    ("-x", "K", -1, 0, 0, 0),
    ("+y", "J", 0, 1, 0, 0),
    ("-y", "L", 0, -1, 0, 0),
    ("+z", "R", 0, 0, 1, 0),
    ("-z", "F", 0, 0, -1, 0),
    ("yaw +", "Z", 0, 0, 0, 1),
    ("yaw -", "X", 0, 0, 0, -1),
]
GRIPPER_KEYS = (("open", "N", 1.0), ("close", "M", -1.0))
PUSH_KEY = "P"


def _by_user(action: Callable[[], object]) -> Callable[[Any], None]:
    """A GUI callback running `action` only for events a person caused (server-side value changes have no client)."""

    def callback(event: Any) -> None:
        if getattr(event, "client", None) is not None:
            action()

    return callback


def _always(action: Callable[[], object]) -> Callable[[Any], None]:
    def callback(_event: Any) -> None:
        action()

    return callback


class TeleopPanel:
    """Controls and readouts of one client; `update` shows a snapshot."""

    def __init__(self, client: viser.ClientHandle, session: TeleopSession, task_names: list[str]) -> None:
        self.client = client
        self.session = session
        me = client.client_id
        gui = client.gui
        self._controls: list[Any] = []
        self._is_controller: bool | None = None
        self._task = session.task.name

        self.status = gui.add_markdown("connecting ...")
        self.take = gui.add_button("take control", color="orange", hint="become the one client that moves the arm")
        self.take.on_click(_by_user(lambda: session.take_control(me)))
        self.rearm = gui.add_button(
            "re-arm the robot", color="red", hint="clear the fault once the robot is safe", visible=False
        )
        self.rearm.on_click(_by_user(lambda: session.rearm(me)))
        self._controls.append(self.rearm)

        with gui.add_folder("Task and configuration"):
            self.task = gui.add_dropdown("task", tuple(task_names), initial_value=session.task.name)
            self.task.on_update(_by_user(lambda: session.select_task(me, str(self.task.value))))
            sample = gui.add_button("sample (train)", hint="reset to a configuration drawn from the train distribution")
            sample.on_click(_by_user(lambda: session.reset(me)))
            self.x = gui.add_number("object x (m)", 0.0, min=-0.3, max=0.3, step=0.005)
            self.y = gui.add_number("object y (m)", 0.0, min=-0.3, max=0.3, step=0.005)
            self.yaw = gui.add_number("object yaw (deg)", 0.0, min=-180.0, max=180.0, step=1.0)
            typed = gui.add_button("reset to typed", hint="reset to the configuration typed above")
            typed.on_click(_by_user(lambda: session.reset(me, self._typed_config())))
            self._controls += [self.task, sample, self.x, self.y, self.yaw, typed]

        with gui.add_folder("Drive"):
            self.step_cm = gui.add_slider("step (cm)", min=0.2, max=2.0, step=0.1, initial_value=1.0)
            self.yaw_step = gui.add_slider("yaw step (deg)", min=0.5, max=4.0, step=0.5, initial_value=2.0)
            for row in (JOGS[0:2], JOGS[2:4], JOGS[4:6], JOGS[6:8]):
                for label, key, dx, dy, dz, dyaw in row:
                    button = gui.add_button(label, hint=f"key {key}")
                    jog = self._jogger(dx, dy, dz, dyaw)
                    button.on_click(_by_user(jog))
                    command = gui.add_command(f"jog {label}", hotkey=cast(HotkeyKey, key))
                    command.on_trigger(_always(jog))
                    self._controls.append(button)
            self.gripper = gui.add_slider("gripper (mm)", min=0.0, max=110.0, step=1.0, initial_value=50.0)
            self.gripper.on_update(_by_user(lambda: session.set_gripper(me, self.gripper.value / 1000.0)))
            for label, key, sign in GRIPPER_KEYS:
                button = gui.add_button(label, hint=f"key {key}")
                nudge = self._nudger(sign)
                button.on_click(_by_user(nudge))
                gui.add_command(f"gripper {label}", hotkey=cast(HotkeyKey, key)).on_trigger(_always(nudge))
                self._controls.append(button)
            push = gui.add_button("push the object", color="red", hint=f"key {PUSH_KEY}: a disturbance")
            push.on_click(_by_user(lambda: session.push(me)))
            gui.add_command("push the object", hotkey=cast(HotkeyKey, PUSH_KEY)).on_trigger(
                _always(lambda: session.push(me))
            )
            self._controls += [self.gripper, push]

        with gui.add_folder("Recording"):
            self.recording = gui.add_markdown("not recording")
            record = gui.add_button("record", color="red", hint="reset to this configuration and record")
            record.on_click(_by_user(lambda: session.start_recording(me)))
            stop = gui.add_button("stop")
            stop.on_click(_by_user(lambda: session.stop_recording(me)))
            self.success = gui.add_checkbox("success", initial_value=True, hint="label the episode a success")
            save = gui.add_button("save", color="green")
            save.on_click(_by_user(lambda: session.save_recording(me, bool(self.success.value))))
            discard = gui.add_button("discard")
            discard.on_click(_by_user(lambda: session.discard_recording(me)))
            rerecord = gui.add_button("re-record", hint="discard, reset to the same configuration, record again")
            rerecord.on_click(_by_user(lambda: session.rerecord(me)))
            self._controls += [record, stop, self.success, save, discard, rerecord]

        with gui.add_folder("Cameras"):
            blank = np.zeros((session.resolution[1], session.resolution[0], 3), np.uint8)
            self.images = {cam.name: gui.add_image(blank, label=cam.name) for cam in session.sim.cameras}
        self.event = gui.add_markdown("")

    def _typed_config(self) -> ObjectConfig:
        return ObjectConfig(float(self.x.value), float(self.y.value), float(self.yaw.value))

    def _jogger(self, dx: float, dy: float, dz: float, dyaw: float) -> Callable[[], bool]:
        me = self.client.client_id

        def jog() -> bool:
            step = self.step_cm.value / 100.0
            return self.session.jog(me, dp_W=(dx * step, dy * step, dz * step), dyaw_deg=dyaw * self.yaw_step.value)

        return jog

    def _nudger(self, sign: float) -> Callable[[], bool]:
        me = self.client.client_id
        return lambda: self.session.nudge_gripper(me, sign * self.step_cm.value / 100.0)

    def update(self, s: Snapshot) -> None:
        """Show one step's state."""
        me = self.client.client_id
        controller = s.controller_id == me
        if controller != self._is_controller:
            self._is_controller = controller
            for control in self._controls:
                control.disabled = not controller
            self.take.disabled = controller
        if s.task != self._task:
            self._task = s.task
            set_value(self.task, s.task)
        who = "you" if controller else ("nobody" if s.controller_id is None else f"client {s.controller_id}")
        p = s.X_WE[:3, 3]
        yaw = np.rad2deg(np.arctan2(s.X_WE[1, 0], s.X_WE[0, 0]))
        state = "holding still" if s.holding else ("moving (clamped)" if s.clamped else "moving")
        fault = f"  \n**robot fault: {s.fault}** (nothing is commanded until re-armed)" if s.fault else ""
        self.status.content = (
            f"**{s.task}** · t {s.time_s:.1f} s · controlled by **{who}**  \n"
            f"hand x {p[0]:.3f} y {p[1]:.3f} z {p[2]:.3f} m, yaw {yaw:+.1f} deg · "
            f"gripper {s.gripper_width_m * 1000:.0f} mm · {state}{fault}"
        )
        self.rearm.visible = s.fault is not None
        c = s.object_config
        for handle, value in ((self.x, c.x), (self.y, c.y), (self.yaw, c.yaw_deg)):
            if abs(handle.value - value) > 1e-9:
                set_value(handle, round(value, 4))
        width_mm = round(s.gripper_target_m * 1000.0)
        if not controller and abs(self.gripper.value - width_mm) >= 1:
            set_value(self.gripper, width_mm)
        if s.recording is RecordingState.idle:
            self.recording.content = "not recording"
        else:
            verb = "recording" if s.recording is RecordingState.recording else "stopped (save or discard)"
            self.recording.content = f"**{verb}** episode {s.recording_episode_id}: {s.recorded_frames} frames"
        for name, rgb in s.images.items():
            image = self.images.get(name)
            if image is not None:
                image.image = rgb
        if s.messages:
            self.event.content = " · ".join(s.messages)
