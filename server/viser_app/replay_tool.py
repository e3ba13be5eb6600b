"""Rollout replay: a recorded episode (demonstration or evaluation rollout) in 3D, scrubbed or played in time.

Tab "Replay". The arm is posed from the recorded joint positions `q` and gripper width, the object from
`ground_truth/X_WO` (a kinematic copy of the task's station, no physics). Each recorded camera image is on a board
beside it with the policy's keypoints (`policy/keypoints`, as server/services/episode_media.py turns them into
pixels) drawn over it; 3D keypoints, and 2D ones where the policy camera's depth was recorded, are drawn in the scene.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import viser
from PIL import Image, ImageDraw

from server.db.engine import Database
from server.services.episode_media import KEYPOINTS_KEY, keypoints_px, keypoints_unit
from server.services.inspection_catalog import EpisodeChoice, recorded_episodes, task_config
from server.viser_app.drake_geometry import BodyGeometry, body_poses, station_geometry
from server.viser_app.gui_input import set_value
from server.viser_app.image_board import ImageBoard, pixel_to_W
from server.viser_app.scene import wxyz_xyz
from sim.episode_reader import EpisodeReader

log = logging.getLogger("vmc.viser.replay")

ROOT = "/replay"
ORIGIN_W = np.array([0.0, -5.0, 0.0])  # this tool's region of the world (teleop stands at the origin)
BOARD_OFFSET = np.array([-0.3, 0.75, 1.2])
NONE = "none"
BLANK_SIZE = (160, 120)  # canvas for 2D keypoints of a rollout that recorded no images
KEYPOINT_COLOURS = np.array([[255, 60, 60], [60, 200, 60], [60, 120, 255], [255, 200, 0]], np.uint8)


@dataclass
class Recording:
    """What the replay needs of one episode, read once."""

    episode: EpisodeChoice
    times_s: np.ndarray  # (T,)
    poses: list[dict[str, np.ndarray]]  # per frame, X_WB by body key
    cameras: list[str]  # cameras with images
    keypoints_uv: dict[str, list[Any]] | None  # per camera, per frame [[u, v] | None, ...]
    keypoints_unit: list[Any] | None  # 2D keypoints in [-1, 1] when no images were recorded
    keypoints_W: np.ndarray | None  # (T, P, 3) world points, where known
    attrs: dict[str, Any]
    reader: EpisodeReader

    @property
    def frame_count(self) -> int:
        return len(self.times_s)


class KinematicStation:
    """The task's station, posed from recorded joint positions (one per task, shared by every client)."""

    def __init__(self, task: str, config: dict[str, object]) -> None:
        from sim.scenario import Scenario
        from sim.simulation import StationSim
        from sim.tasks import TaskConfig

        self.task = task
        self.sim = StationSim(Scenario(task=TaskConfig.model_validate(config), render=False))
        self.geometry: list[BodyGeometry] = station_geometry(self.sim)
        self._lock = threading.Lock()

    def poses(self, q: np.ndarray, width_m: float, X_WO: np.ndarray) -> dict[str, np.ndarray]:
        """World pose of every body with the arm at q, the gripper at width_m and the object at X_WO."""
        from pydrake.math import RigidTransform

        st = self.sim.station
        plant: Any = st.plant  # pydrake's stubs type arrays and bodies too narrowly
        with self._lock:
            context = plant.GetMyMutableContextFromRoot(self.sim.context)
            plant.SetPositions(context, st.iiwa, np.asarray(q, float))
            plant.SetPositions(context, st.wsg, np.array([width_m / 2.0, width_m / 2.0]))
            plant.SetFreeBodyPose(context, st.object_body, RigidTransform(cast(Any, np.asarray(X_WO, float))))
            return body_poses(self.sim)


def read_recording(reader: EpisodeReader, episode: EpisodeChoice, station: KinematicStation) -> Recording:
    """Every frame's body poses and keypoints of the episode."""
    keys = set(reader.keys())
    T = reader.frame_count
    q = reader.array("q")
    width = reader.array("gripper_width_m").reshape(T, -1)[:, 0] if "gripper_width_m" in keys else np.zeros(T)
    X_WO = reader.array("ground_truth/X_WO") if "ground_truth/X_WO" in keys else np.tile(np.eye(4), (T, 1, 1))
    poses = [station.poses(q[t], float(width[t]), X_WO[t]) for t in range(T)]
    cameras = reader.camera_names()
    sizes = {}
    for c in cameras:
        shape = reader.frame(0, [f"cameras/{c}/rgb"])[f"cameras/{c}/rgb"].shape
        sizes[c] = (int(shape[1]), int(shape[0]))
    uv = keypoints_px(reader, sizes) if cameras else None
    unit = keypoints_unit(reader) if not cameras else None
    keypoints_W = None
    if KEYPOINTS_KEY in keys:
        points = reader.array(KEYPOINTS_KEY).astype(np.float64)  # (T, P, 2) or (T, P, 3)
        if points.shape[-1] == 3:
            keypoints_W = points
        elif uv:  # 2D keypoints on the policy camera: through its recorded depth
            camera = next(iter(uv))
            if f"cameras/{camera}/depth_mm" in keys:
                keypoints_W = _backproject(reader, camera, uv[camera])
    times = reader.array("time").astype(float).ravel() if "time" in keys else np.arange(T, dtype=float)
    return Recording(episode, times, poses, cameras, uv, unit, keypoints_W, dict(reader.attrs), reader)


def _backproject(reader: EpisodeReader, camera: str, uv: list[Any]) -> np.ndarray:
    p = f"cameras/{camera}"
    depth, K, X_WC = reader.array(f"{p}/depth_mm"), reader.array(f"{p}/K"), reader.array(f"{p}/X_WC")
    h, w = depth.shape[1:3]
    out = np.full((len(uv), len(uv[0]) if uv else 0, 3), np.nan)
    for t, frame in enumerate(uv):
        for i, point in enumerate(frame):
            if point is None:
                continue
            u, v = min(w - 1, max(0, round(point[0]))), min(h - 1, max(0, round(point[1])))
            p_W = pixel_to_W(depth[t], K[t], X_WC[t], (u, v))
            if p_W is not None:
                out[t, i] = p_W
    return out


def draw_keypoints(rgb: np.ndarray, points: list[Any] | None) -> np.ndarray:
    """The image with numbered keypoint dots ([[u, v] | None, ...] in its pixels)."""
    if not points:
        return rgb
    picture = Image.fromarray(np.ascontiguousarray(rgb[..., :3]))
    draw = ImageDraw.Draw(picture)
    r = max(2, min(picture.size) // 60)
    for i, point in enumerate(points):
        if point is None:
            continue
        u, v = point
        colour = tuple(int(c) for c in KEYPOINT_COLOURS[i % len(KEYPOINT_COLOURS)])
        draw.ellipse((u - r, v - r, u + r, v + r), fill=colour, outline=(0, 0, 0))
    return np.asarray(picture)


class ReplayView:
    """One client's replay: episode choice, time slider, play, the posed station, images and keypoints."""

    def __init__(self, client: viser.ClientHandle, tab: viser.GuiTabHandle, tool: ReplayTool) -> None:
        self.client = client
        self.tool = tool
        self.recording: Recording | None = None
        self.index = 0
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stop = threading.Event()
        self._frames: dict[str, viser.FrameHandle] = {}
        self._nodes: list[viser.SceneNodeHandle] = []
        self._keypoints: viser.PointCloudHandle | None = None
        self._drawn_task: str | None = None
        self.board = ImageBoard(client, f"{ROOT}/board", ORIGIN_W + BOARD_OFFSET)
        self.episodes: list[EpisodeChoice] = []
        gui = client.gui
        with tab:
            gui.add_markdown("Replay a recorded demonstration or evaluation rollout; scrub the time slider or play.")
            self.episode = gui.add_dropdown("episode", (NONE,), initial_value=NONE)
            self.time = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
            self.play = gui.add_button("play")
            self.speed = gui.add_slider("speed", min=0.25, max=4.0, step=0.25, initial_value=1.0)
            self.look = gui.add_button("look at the replay")
            self.refresh = gui.add_button("refresh episodes")
            self.readout = gui.add_markdown("choose an episode")
        self.episode.on_update(lambda e: self._guard(self.open, e))
        self.time.on_update(lambda e: self._guard(lambda: self.show(int(self.time.value)), e))
        self.speed.on_update(lambda e: self._guard(lambda: None, e))
        self.play.on_click(lambda _e: self._guard(self.toggle_play))
        self.look.on_click(lambda _e: self._guard(self.look_at))
        self.refresh.on_click(lambda _e: self._guard(self.reload))
        self._player = threading.Thread(target=self._play_loop, name=f"replay-{client.client_id}", daemon=True)
        self._player.start()
        with self._lock:  # callbacks (a browser's echoes) wait until the first episode is on screen
            self.reload()

    def _guard(self, fn: Any, event: Any = None) -> None:
        if event is not None and getattr(event, "client_id", 0) is None:
            return  # viser also calls on_update when the server sets a value: only users' changes count
        try:
            fn()
        except Exception as exc:  # a broken episode must not take the tab down
            log.exception("replay callback failed")
            self.readout.content = f"**error:** {type(exc).__name__}: {exc}"

    def reload(self) -> None:
        self.episodes = recorded_episodes(self.tool.db)
        labels = tuple(e.label for e in self.episodes) or (NONE,)
        keep = self.episode.value if self.episode.value in labels else labels[0]
        self.episode.options = labels
        set_value(self.episode, keep)
        self.load()

    def choose(self, episode_id: int) -> None:
        """Open episode `episode_id` (what the dropdown does)."""
        set_value(self.episode, next(e.label for e in self.episodes if e.episode_id == episode_id))
        self.open()

    def open(self) -> None:
        """Load the chosen episode and bring the camera to it (a user's choice; attaching moves no camera).

        A browser echoes a dropdown's value back when its options change: the episode on screen is not reloaded.
        """
        with self._lock:
            choice = next((e for e in self.episodes if e.label == self.episode.value), None)
            if choice is None or (self.recording is not None and self.recording.episode.label == choice.label):
                return
            self.load()
            self.look_at()

    def load(self) -> None:
        with self._lock:
            self._playing.clear()
            self.play.label = "play"
            choice = next((e for e in self.episodes if e.label == self.episode.value), None)
            if choice is None:
                return
            station = self.tool.station(choice.task)
            reader = EpisodeReader(self.tool.data_dir / choice.store_path)
            self.recording = read_recording(reader, choice, station)
            if self._drawn_task != choice.task:
                self._draw_station(station.geometry)
                self._drawn_task = choice.task
            self.board.clear()
            self.time.max = max(1, self.recording.frame_count - 1)
            set_value(self.time, 0)
            self.show(0)

    def _draw_station(self, geometry: list[BodyGeometry]) -> None:
        for node in [*self._nodes, *self._frames.values()]:
            node.remove()
        self._frames, self._nodes = {}, []
        scene = self.client.scene
        root = scene.add_frame(f"{ROOT}/station", show_axes=False, position=tuple(ORIGIN_W))
        self._nodes.append(root)
        for i, g in enumerate(geometry):
            if g.body not in self._frames:
                self._frames[g.body] = scene.add_frame(f"{ROOT}/station/{g.body}", show_axes=False)
            wxyz, xyz = wxyz_xyz(g.X_BG)
            self._nodes.append(
                scene.add_mesh_trimesh(f"{ROOT}/station/{g.body}/visual_{i}", g.mesh, wxyz=wxyz, position=xyz)
            )

    def show(self, index: int) -> None:
        """Draw frame `index`: the station's pose, the images with keypoints, keypoints in 3D, the readout."""
        with self._lock:
            rec = self.recording
            if rec is None:
                return
            index = min(max(0, index), rec.frame_count - 1)
            with self.client.atomic():
                for key, X in rec.poses[index].items():
                    frame = self._frames.get(key)
                    if frame is not None:
                        frame.wxyz, frame.position = wxyz_xyz(X)
                self._draw_images(rec, index)
                self._draw_keypoints_W(rec, index)
                self.readout.content = self._readout(rec, index)
            self.index = index  # what is on screen now

    def _draw_images(self, rec: Recording, index: int) -> None:
        for col, camera in enumerate(rec.cameras):
            key = f"cameras/{camera}/rgb"
            rgb = rec.reader.frame(index, [key])[key]
            points = rec.keypoints_uv.get(camera, [None] * rec.frame_count)[index] if rec.keypoints_uv else None
            self.board.show(camera, draw_keypoints(rgb, points), col, 0, camera, format="jpeg")
        if not rec.cameras and rec.keypoints_unit is not None:
            w, h = BLANK_SIZE
            size = np.array([w, h], float)
            points = [list((np.asarray(p) + 1.0) / 2.0 * size - 0.5) for p in rec.keypoints_unit[index]]
            blank = np.full((h, w, 3), 40, np.uint8)
            self.board.show("policy", draw_keypoints(blank, points), 0, 0, "policy keypoints (no images recorded)")

    def _draw_keypoints_W(self, rec: Recording, index: int) -> None:
        if rec.keypoints_W is None:
            return
        points = rec.keypoints_W[index]
        keep = np.isfinite(points).all(axis=1)
        colours = KEYPOINT_COLOURS[np.arange(len(points)) % len(KEYPOINT_COLOURS)][keep]
        if self._keypoints is not None:
            self._keypoints.remove()
        self._keypoints = self.client.scene.add_point_cloud(
            f"{ROOT}/keypoints",
            points[keep].astype(np.float32),
            colours,
            point_size=0.015,
            point_shape="circle",
            position=tuple(ORIGIN_W),
        )

    def _readout(self, rec: Recording, index: int) -> str:
        a = rec.attrs
        success = a.get("success")
        outcome = "no outcome recorded" if success is None else ("success" if success else "failure")
        errors = ""
        if "translation_error_m" in a:
            errors = f", final error {100 * float(a['translation_error_m']):.1f} cm"
            errors += f" {float(a.get('rotation_error_deg', 0.0)):.1f} deg"
        has_kp = "with" if (rec.keypoints_uv or rec.keypoints_unit or rec.keypoints_W is not None) else "without"
        return (
            f"**episode {rec.episode.episode_id}** ({rec.episode.source}, {rec.episode.task}): {outcome}{errors}, "
            f"{has_kp} policy keypoints\n\n"
            f"frame {index + 1} of {rec.frame_count}, t = {rec.times_s[index]:.2f} s"
        )

    def toggle_play(self) -> None:
        if self._playing.is_set():
            self._playing.clear()
            self.play.label = "play"
        else:
            if self.recording is not None and self.index >= self.recording.frame_count - 1:
                self.show(0)
            self._playing.set()
            self.play.label = "pause"

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self._playing.wait(0.2):
                continue
            rec = self.recording
            if rec is None:
                self._playing.clear()
                continue
            rate_hz = float(rec.attrs.get("control_rate_hz", 10.0))
            if self._stop.wait(1.0 / (rate_hz * float(self.speed.value))):
                return
            with self._lock:
                if not self._playing.is_set():
                    continue
                nxt = self.index + 1
                if nxt >= rec.frame_count:
                    self._playing.clear()
                    self.play.label = "play"
                    continue
                try:
                    self.show(nxt)
                    set_value(self.time, nxt)
                except Exception:  # the client left mid-play
                    log.debug("replay frame not shown", exc_info=True)
                    self._playing.clear()

    def look_at(self) -> None:
        self.client.camera.up_direction = (0.0, 0.0, 1.0)
        self.client.camera.position = tuple(ORIGIN_W + np.array([2.2, 0.6, 1.3]))
        self.client.camera.look_at = tuple(ORIGIN_W + np.array([0.3, 0.5, 0.45]))

    def close(self) -> None:
        self._stop.set()
        self._playing.clear()


class ReplayTool:
    """Tab "Replay", for every admitted client."""

    title = "Replay"

    def __init__(self, db: Database, data_dir: Path) -> None:
        self.db = db
        self.data_dir = data_dir.resolve()
        self._lock = threading.Lock()
        self._stations: dict[str, KinematicStation] = {}
        self.views: dict[int, ReplayView] = {}

    def station(self, task: str) -> KinematicStation:
        """The kinematic station of `task` (built once)."""
        with self._lock:
            if task not in self._stations:
                self._stations[task] = KinematicStation(task, task_config(self.db, task))
            return self._stations[task]

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        view = ReplayView(client, tab, self)
        with self._lock:
            self.views[client.client_id] = view

    def detach(self, client_id: int) -> None:
        with self._lock:
            view = self.views.pop(client_id, None)
        if view is not None:
            view.close()

    def close(self) -> None:
        with self._lock:
            views = list(self.views.values())
            self.views.clear()
            stations = list(self._stations.values())
            self._stations.clear()
        for view in views:
            view.close()
        for station in stations:
            station.sim.close()
