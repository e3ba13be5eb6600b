"""The teleop tool: one session and its real-time loop, drawn for every admitted client (one controls, others watch)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from server.viser_app.drake_geometry import BodyGeometry, station_geometry
from server.viser_app.recording import RecordingState
from server.viser_app.scene import StationScene, rigid_transform
from server.viser_app.teleop import TeleopSession
from server.viser_app.teleop_loop import TeleopLoop
from server.viser_app.teleop_panel import TeleopPanel
from server.viser_app.teleop_snapshot import Snapshot
from sim.station import CameraSpec

log = logging.getLogger("vmc.teleop")


@dataclass
class _View:
    scene: StationScene
    panel: TeleopPanel
    target_version: int = -1
    geometry_version: int = 0


class TeleopTool:
    """Tab "Teleop": the station in 3D, its cameras, and the controls of `TeleopSession`."""

    title = "Teleop"

    def __init__(self, make_session: Callable[[], TeleopSession]) -> None:
        """`make_session` runs in the loop's thread (see TeleopLoop)."""
        self._lock = threading.Lock()
        self._views: dict[int, _View] = {}
        self._last: Snapshot | None = None
        self.loop = TeleopLoop(make_session, active=self._active)
        self.session = self.loop.start()
        self._geometry: list[BodyGeometry] = station_geometry(self.session.sim)
        self._cameras: list[CameraSpec] = list(self.session.sim.cameras)
        self._geometry_version = 0
        self.loop.publish = self.publish

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        me = client.client_id

        def on_gizmo(X_WE_target: np.ndarray) -> None:
            self.session.set_target(me, rigid_transform(X_WE_target))

        with self._lock:
            geometry, cameras, version = self._geometry, self._cameras, self._geometry_version
        with tab:
            panel = TeleopPanel(client, self.session, list(self.session.tasks))
        scene = StationScene(client, geometry, cameras, on_gizmo)
        with self._lock:
            self._views[me] = _View(scene, panel, geometry_version=version)
            last = self._last
        if self.session.controller_id is None:
            self.session.take_control(me)  # the first one in drives; later ones watch until "take control"
        if last is not None:
            self._show(self._views[me], last)

    def _active(self) -> bool:
        recorder = self.loop.session.recorder
        with self._lock:
            watched = bool(self._views)
        return watched or (recorder is not None and recorder.state is RecordingState.recording)

    def detach(self, client_id: int) -> None:
        with self._lock:
            self._views.pop(client_id, None)
        self.session.release(client_id)  # the arm holds still if that was the controller

    def publish(self, snapshot: Snapshot) -> None:
        """Called by the loop thread after every step."""
        if snapshot.geometry_version != self._geometry_version:
            with self._lock:
                self._geometry = station_geometry(self.session.sim)
                self._cameras = list(self.session.sim.cameras)
                self._geometry_version = snapshot.geometry_version
        with self._lock:
            self._last = snapshot
            views = list(self._views.values())
        for view in views:
            try:
                self._show(view, snapshot)
            except Exception:  # a client that just left, say; the loop goes on
                log.debug("could not update a client", exc_info=True)

    def _show(self, view: _View, snapshot: Snapshot) -> None:
        if view.geometry_version != snapshot.geometry_version:
            with self._lock:
                geometry, cameras = self._geometry, self._cameras
            view.scene.rebuild(geometry, cameras)
            view.geometry_version = snapshot.geometry_version
        view.scene.update(snapshot.body_poses)
        if snapshot.target_version != view.target_version:
            view.target_version = snapshot.target_version
            if snapshot.target_source != view.scene.client.client_id:
                view.scene.move_gizmo(snapshot.X_WE_target)
        view.panel.update(snapshot)

    def stats(self) -> dict[str, object]:
        return self.loop.stats()

    def close(self) -> None:
        self.loop.stop()
