"""The correspondence explorer: click a pixel of a recorded image, see where the descriptor model finds that point.

Tab "Correspondence". The source image and the heatmaps lie on a board in the 3D view (viser clicks work on scene
images, see image_board.py), beside the point cloud of the source frame with the clicked point and its best match in
the other camera drawn in it. Heatmaps come from the heatmap service (server/services/heatmaps.py), whose caches
make a second click on the same images cost only the distance computation and the overlay.
"""

from __future__ import annotations

import io
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import viser
from PIL import Image

from server.db.engine import Database
from server.errors import ServiceError
from server.schemas.heatmaps import HeatmapRequest, HeatmapResponse, HeatmapSource, HeatmapTarget
from server.services.heatmaps import HeatmapService, service_for
from server.services.inspection_catalog import EpisodeChoice, ModelChoice, descriptor_models, recorded_episodes
from server.viser_app.descriptor_pick_tool import DescriptorPickPanel
from server.viser_app.image_board import ImageBoard, pixel_point_W, pixel_to_W, point_cloud_W
from sim.episode_store import EpisodeReader

log = logging.getLogger("vmc.viser.explorer")

ROOT = "/explorer"
ORIGIN_W = np.array([0.0, 5.0, 0.0])  # this tool's region of the world: the teleop station stands at the origin
BOARD_OFFSET = np.array([-0.6, -0.45, 1.35])  # top-left corner of the image board, from ORIGIN_W
# The point cloud (world coordinates) is drawn shifted so that the table stands left of the board, at its height.
CLOUD_OFFSET = np.array([-1.15, -1.2, 0.75])
CLOUD_WIDTH_M = 1.4  # room the cloud takes left of the board
NONE = "none"
SOURCE_TILE = "source"
DEFAULT_SIGMA = 0.5  # the heatmap service's default kernel width


@dataclass
class TargetRef:
    episode_id: int
    frame: int
    camera: str

    def text(self) -> str:
        return f"episode {self.episode_id} frame {self.frame} {self.camera}"


@dataclass
class ClickResult:
    """What one click showed: per model label (A, B), the service's answer; the source pixel's 3D point."""

    seq: int
    u: int
    v: int
    responses: dict[str, HeatmapResponse]
    targets: list[TargetRef]
    source_point_W: np.ndarray | None
    elapsed_s: float


@dataclass
class _Source:
    reader: EpisodeReader
    episode: EpisodeChoice
    frame: int
    camera: str
    rgb: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray


@dataclass
class _State:
    models: list[ModelChoice] = field(default_factory=list)
    episodes: list[EpisodeChoice] = field(default_factory=list)
    source: _Source | None = None
    extra_targets: list[TargetRef] = field(default_factory=list)
    last_pixel: tuple[int, int] | None = None
    seq: int = 0
    last: ClickResult | None = None


def set_value(handle: Any, value: object) -> None:
    """Set a GUI input's value from the server (viser's stubs type `value` read-only; it is assignable)."""
    handle.value = value


def decode_png(data_b64: str) -> np.ndarray:
    """(H, W, 3) uint8 of a base64 PNG."""
    import base64

    return np.asarray(Image.open(io.BytesIO(base64.b64decode(data_b64))).convert("RGB"))


class ExplorerView:
    """One client's explorer: its controls, its board and point cloud, and what it last showed."""

    def __init__(self, client: viser.ClientHandle, tab: viser.GuiTabHandle, tool: ExplorerTool) -> None:
        self.client = client
        self.tool = tool
        self.service: HeatmapService = tool.service
        self.state = _State()
        self._lock = threading.RLock()  # callbacks run in a thread pool; one click at a time per client
        origin = ORIGIN_W + BOARD_OFFSET
        self.board = ImageBoard(client, f"{ROOT}/board", origin)
        self._cloud: viser.PointCloudHandle | None = None
        self._markers: dict[str, viser.IcosphereHandle] = {}
        self._pixel_marker: viser.IcosphereHandle | None = None
        gui = client.gui
        with tab:
            gui.add_markdown(
                "Pick a descriptor model and an image, then **click a pixel on the source image** (left on the board "
                "in the 3D view): heatmaps show where the model finds that point in the other camera and in the "
                "frames you add below. Lighter means closer in descriptor space; the reticle is the best match."
            )
            self.model_a = gui.add_dropdown("model", (NONE,), initial_value=NONE)
            self.model_b = gui.add_dropdown("compare with", (NONE,), initial_value=NONE)
            self.episode = gui.add_dropdown("episode", (NONE,), initial_value=NONE)
            self.frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
            self.camera = gui.add_dropdown("camera", (NONE,), initial_value=NONE)
            self.sigma = gui.add_slider("kernel width", min=0.05, max=3.0, step=0.05, initial_value=DEFAULT_SIGMA)
            with gui.add_folder("pixel", expand_by_default=False):
                self.u = gui.add_number("u", initial_value=0, min=0, step=1)
                self.v = gui.add_number("v", initial_value=0, min=0, step=1)
                self.show_pixel = gui.add_button("show this pixel")
            with gui.add_folder("other episodes"):
                self.target_episode = gui.add_dropdown("episode ", (NONE,), initial_value=NONE)
                self.target_frame = gui.add_number("its frame", initial_value=0, min=0, step=1)
                self.target_camera = gui.add_dropdown("its camera", ("left", "right"), initial_value="left")
                self.add_target = gui.add_button("add target")
                self.clear_targets = gui.add_button("clear targets")
                self.targets_text = gui.add_markdown("targets: the other camera at the same time")
            self.look = gui.add_button("look at the images")
            self.refresh = gui.add_button("refresh lists")
            self.readout = gui.add_markdown("no pixel clicked yet")
            self.picker = DescriptorPickPanel(gui, self)
        self._wire()
        with self._lock:  # callbacks (a browser's echoes) wait until the lists and the source are shown
            self.reload_lists()  # the camera stays where it is (teleop's view) until "look at the images"

    def look_at_all(self) -> None:
        """Point this client's camera at the point cloud and the whole board."""
        self.board.look(cols=2 + len(self.state.extra_targets), rows=2, left_m=CLOUD_WIDTH_M)

    # -- wiring ----------------------------------------------------------------------------------------------
    def _wire(self) -> None:
        def guarded(fn: object) -> object:
            def run(event: object) -> None:
                if getattr(event, "client_id", 0) is None:
                    return  # viser also calls on_update when the server sets a value: only users' changes count
                try:
                    fn()  # type: ignore[operator]
                except ServiceError as exc:
                    self.readout.content = f"**error:** {exc}"
                except Exception as exc:  # the UI must survive a bad episode or model file
                    log.exception("explorer callback failed")
                    self.readout.content = f"**error:** {type(exc).__name__}: {exc}"

            return run

        self.model_a.on_update(guarded(self.requery))  # type: ignore[arg-type]
        self.model_b.on_update(guarded(self.requery))  # type: ignore[arg-type]
        self.episode.on_update(guarded(self.source_changed))  # type: ignore[arg-type]
        self.frame.on_update(guarded(self.source_changed))  # type: ignore[arg-type]
        self.camera.on_update(guarded(self.source_changed))  # type: ignore[arg-type]
        self.sigma.on_update(guarded(self.requery))  # type: ignore[arg-type]
        self.show_pixel.on_click(guarded(lambda: self.click(int(self.u.value), int(self.v.value))))  # type: ignore[arg-type]
        self.add_target.on_click(guarded(self._add_target))  # type: ignore[arg-type]
        self.clear_targets.on_click(guarded(self._clear_targets))  # type: ignore[arg-type]
        self.look.on_click(guarded(self.look_at_all))  # type: ignore[arg-type]
        self.refresh.on_click(guarded(self.reload_lists))  # type: ignore[arg-type]

    # -- choices ---------------------------------------------------------------------------------------------
    def reload_lists(self) -> None:
        """Read the descriptor models and episodes again; keep the current choices where they still exist."""
        with self._lock:
            st = self.state
            st.models = descriptor_models(self.tool.db)
            st.episodes = recorded_episodes(self.tool.db)
            labels = tuple(m.label for m in st.models) or (NONE,)
            keep_a = self.model_a.value if self.model_a.value in labels else labels[0]
            self.model_a.options = labels
            set_value(self.model_a, keep_a)
            self.model_b.options = (NONE, *(m.label for m in st.models))
            if self.model_b.value not in self.model_b.options:
                set_value(self.model_b, NONE)
            episode_labels = tuple(e.label for e in st.episodes) or (NONE,)
            keep_e = self.episode.value if self.episode.value in episode_labels else episode_labels[0]
            self.episode.options = episode_labels
            set_value(self.episode, keep_e)
            self.target_episode.options = episode_labels
            if self.target_episode.value not in episode_labels:
                set_value(self.target_episode, episode_labels[-1] if len(episode_labels) > 1 else episode_labels[0])
            if not st.models:
                self.readout.content = "no descriptor model yet: train one (`vmc train descriptors`), then refresh"
            self.load_source()

    def model_ids(self) -> dict[str, int]:
        """The chosen models by label: A, and B when comparing."""
        by_label = {m.label: m.artifact_id for m in self.state.models}
        out = {}
        if self.model_a.value in by_label:
            out["A"] = by_label[self.model_a.value]
        if self.model_b.value in by_label and by_label[self.model_b.value] != out.get("A"):
            out["B"] = by_label[self.model_b.value]
        return out

    def _episode(self, label: str) -> EpisodeChoice | None:
        return next((e for e in self.state.episodes if e.label == label), None)

    def choose(self, episode_id: int, frame: int = 0, camera: str | None = None) -> None:
        """Select the source image (what a user does with the dropdowns)."""
        with self._lock:
            choice = next(e for e in self.state.episodes if e.episode_id == episode_id)
            set_value(self.episode, choice.label)
            self.load_source(frame=frame, camera=camera)

    def source_changed(self) -> None:
        """The user chose another episode, frame or camera (a browser's echo of the same choice changes nothing)."""
        with self._lock:
            if self._episode(self.episode.value) is None:
                return
            src = self.state.source
            same = src is not None and (src.episode.label, src.frame, src.camera) == (
                self.episode.value,
                int(self.frame.value),
                self.camera.value,
            )
            if not same:
                self.load_source()

    def load_source(self, frame: int | None = None, camera: str | None = None) -> None:
        """Show the chosen episode's frame and camera as the source image; forget the last click."""
        with self._lock:
            st = self.state
            choice = self._episode(self.episode.value)
            if choice is None:
                st.source = None
                self.board.clear()
                return
            reader = EpisodeReader(self.tool.data_dir / choice.store_path)
            cameras = [c for c in reader.camera_names() if f"cameras/{c}/rgb" in set(reader.keys())]
            if not cameras:
                st.source = None
                self.board.clear()
                self.readout.content = f"episode {choice.episode_id} has no camera images"
                return
            self.camera.options = tuple(cameras)
            if camera is not None:
                set_value(self.camera, camera)
            elif self.camera.value not in cameras:
                set_value(self.camera, cameras[0])
            last = max(0, len(reader) - 1)
            self.frame.max = max(1, last)
            if frame is not None:
                set_value(self.frame, frame)
            index = min(int(self.frame.value), last)
            cam = self.camera.value
            p = f"cameras/{cam}"
            f = reader.frame(index, [f"{p}/rgb", f"{p}/depth_mm", f"{p}/K", f"{p}/X_WC"])
            st.source = _Source(
                reader, choice, index, cam, f[f"{p}/rgb"][..., :3], f[f"{p}/depth_mm"], f[f"{p}/K"], f[f"{p}/X_WC"]
            )
            st.last_pixel = None
            if self._pixel_marker is not None:
                self._pixel_marker.visible = False
            h, w = st.source.rgb.shape[:2]
            self.u.max, self.v.max = w - 1, h - 1
            self.board.clear()
            caption = f"source: episode {choice.episode_id} frame {index} {cam} (click a pixel)"
            tile = self.board.show(SOURCE_TILE, self.source_image(), 0, 0, caption)
            tile.on_click(self._on_source_click)
            self._draw_cloud(reader, index)

    def source_image(self) -> np.ndarray:
        """The source image with the picked descriptor-set points drawn on it (the clicked pixel is a marker node,
        so that a click does not re-send the source image)."""
        src = self.state.source
        assert src is not None
        return self.picker.decorate(src.rgb, src.episode.episode_id, src.frame, src.camera)

    def redraw_source(self) -> None:
        with self._lock:
            if self.state.source is not None:
                self.board.show(SOURCE_TILE, self.source_image(), 0, 0)

    def _draw_cloud(self, reader: EpisodeReader, index: int) -> None:
        points, colours = [], []
        for cam in reader.camera_names():
            p = f"cameras/{cam}"
            if f"{p}/depth_mm" not in set(reader.keys()):
                continue
            f = reader.frame(index, [f"{p}/rgb", f"{p}/depth_mm", f"{p}/K", f"{p}/X_WC"])
            pts, cols = point_cloud_W(f[f"{p}/rgb"], f[f"{p}/depth_mm"], f[f"{p}/K"], f[f"{p}/X_WC"], 30_000)
            points.append(pts)
            colours.append(cols)
        for marker in self._markers.values():
            marker.remove()
        self._markers = {}
        if self._cloud is not None:
            self._cloud.remove()
            self._cloud = None
        if points:
            self._cloud = self.client.scene.add_point_cloud(
                f"{ROOT}/cloud",
                np.concatenate(points),
                np.concatenate(colours),
                point_size=0.004,
                position=ORIGIN_W + CLOUD_OFFSET,
            )

    def _add_target(self) -> None:
        with self._lock:
            choice = self._episode(self.target_episode.value)
            if choice is None:
                return
            frame = min(int(self.target_frame.value), choice.frame_count - 1)
            self.state.extra_targets.append(TargetRef(choice.episode_id, frame, self.target_camera.value))
            self._show_targets()
            self.requery()

    def add_target_frame(self, episode_id: int, frame: int, camera: str) -> None:
        """Add a frame of another episode to the heatmap targets."""
        with self._lock:
            self.state.extra_targets.append(TargetRef(episode_id, frame, camera))
            self._show_targets()
            self.requery()

    def _clear_targets(self) -> None:
        with self._lock:
            self.state.extra_targets = []
            self._show_targets()
            self.requery()

    def _show_targets(self) -> None:
        extra = "".join(f"\n- {t.text()}" for t in self.state.extra_targets)
        self.targets_text.content = "targets: the other camera at the same time" + extra

    # -- clicks ----------------------------------------------------------------------------------------------
    def _on_source_click(self, event: viser.SceneNodePointerEvent[viser.ImageHandle]) -> None:
        uv = self.board.pixel(SOURCE_TILE, event)
        if uv is None:
            return
        try:
            self.click(*uv)
        except ServiceError as exc:
            self.readout.content = f"**error:** {exc}"
        except Exception as exc:
            log.exception("explorer click failed")
            self.readout.content = f"**error:** {type(exc).__name__}: {exc}"

    def requery(self) -> None:
        """Show the last clicked pixel again (another model, kernel width or target list)."""
        with self._lock:
            if self.state.last_pixel is not None:
                self.click(*self.state.last_pixel)

    def targets(self) -> list[TargetRef]:
        """The other camera(s) at the source's time, then the picked frames of other episodes."""
        src = self.state.source
        assert src is not None
        others = [TargetRef(src.episode.episode_id, src.frame, c) for c in self.camera.options if c != src.camera]
        return others + list(self.state.extra_targets)

    def click(self, u: int, v: int) -> ClickResult | None:
        """Heatmaps of source pixel (u, v) over every target, for each chosen model; draws and returns them."""
        with self._lock:
            start = time.perf_counter()
            st = self.state
            src = st.source
            models = self.model_ids()
            if src is None or not models:
                self.readout.content = "choose a descriptor model and an episode with images first"
                return None
            st.last_pixel = (u, v)
            st.seq += 1
            set_value(self.u, u)
            set_value(self.v, v)
            targets = self.targets()
            source = HeatmapSource(episode_id=src.episode.episode_id, frame=src.frame, camera=src.camera, u=u, v=v)
            responses: dict[str, HeatmapResponse] = {}
            for name, artifact_id in models.items():
                request = HeatmapRequest(
                    model_artifact_id=artifact_id,
                    source=source,
                    targets=[HeatmapTarget(episode_id=t.episode_id, frame=t.frame, camera=t.camera) for t in targets],
                    sigma=float(self.sigma.value),
                )
                responses[name] = self.service.heatmaps(request)
            p_W = pixel_to_W(src.depth_mm, src.K, src.X_WC, (u, v))
            result = ClickResult(st.seq, u, v, responses, targets, p_W, 0.0)
            with self.client.atomic():
                self._draw(result)
            result.elapsed_s = time.perf_counter() - start
            st.last = result
            self.picker.on_click(result)
            return result

    def _draw(self, result: ClickResult) -> None:
        src = self.state.source
        assert src is not None
        self._draw_pixel_marker(result.u, result.v)
        wanted = {SOURCE_TILE}
        for row, (name, response) in enumerate(result.responses.items()):
            for col, (target, answer) in enumerate(zip(result.targets, response.targets, strict=True), start=1):
                key = f"{name}_{col}"
                wanted.add(key)
                assert answer.overlay_png_base64 is not None
                caption = f"{name}: {target.text()} best ({answer.best_u}, {answer.best_v})"
                self.board.show(key, decode_png(answer.overlay_png_base64), col, row, caption, format="jpeg")
        self.board.clear(keep=tuple(wanted))
        self._draw_markers(result)
        self.readout.content = self.readout_text(result)

    def _draw_pixel_marker(self, u: int, v: int) -> None:
        p_W = pixel_point_W(self.board.pose(SOURCE_TILE), self.board.size(SOURCE_TILE), (u, v))
        p_W = p_W + np.array([0.004, 0.0, 0.0])  # just in front of the board, towards the viewer
        if self._pixel_marker is None:
            self._pixel_marker = self.client.scene.add_icosphere(
                f"{ROOT}/clicked_pixel", radius=0.004, color=(255, 255, 255), position=tuple(p_W)
            )
        else:
            self._pixel_marker.position = tuple(p_W)
            self._pixel_marker.visible = True

    def _draw_markers(self, result: ClickResult) -> None:
        points: dict[str, tuple[np.ndarray, tuple[int, int, int]]] = {}
        if result.source_point_W is not None:
            points["clicked"] = (result.source_point_W, (255, 255, 255))
        colours = {"A": (230, 40, 40), "B": (40, 120, 240)}
        src = self.state.source
        assert src is not None
        for name, response in result.responses.items():
            for target, answer in zip(result.targets, response.targets, strict=True):
                same_time = target.episode_id == src.episode.episode_id and target.frame == src.frame
                if same_time and answer.point_W is not None:  # the same moment: the same world, the same cloud
                    points[f"{name}_{target.camera}"] = (np.asarray(answer.point_W), colours.get(name, (240, 200, 0)))
        for key in [k for k in self._markers if k not in points]:
            self._markers.pop(key).remove()
        for key, (p_W, colour) in points.items():
            if key in self._markers:
                self._markers[key].position = tuple(ORIGIN_W + CLOUD_OFFSET + p_W)
            else:
                self._markers[key] = self.client.scene.add_icosphere(
                    f"{ROOT}/marker_{key}", radius=0.008, color=colour, position=tuple(ORIGIN_W + CLOUD_OFFSET + p_W)
                )

    def readout_text(self, result: ClickResult) -> str:
        src = self.state.source
        assert src is not None
        lines = [f"**click {result.seq}**: pixel ({result.u}, {result.v}) of {src.camera}, frame {src.frame}"]
        for name, response in result.responses.items():
            label = next((m.label for m in self.state.models if m.artifact_id == self.model_ids()[name]), name)
            lines.append(f"\n**{name}** {label}")
            for target, answer in zip(result.targets, response.targets, strict=True):
                line = (
                    f"- {target.text()}: best match ({answer.best_u}, {answer.best_v}), distance {answer.distance:.3f}"
                )
                same_time = target.episode_id == src.episode.episode_id and target.frame == src.frame
                if same_time and answer.point_W is not None and result.source_point_W is not None:
                    error_cm = 100 * float(np.linalg.norm(np.asarray(answer.point_W) - result.source_point_W))
                    line += f", {error_cm:.1f} cm from the clicked point in 3D"
                lines.append(line)
        return "\n".join(lines)

    def close(self) -> None:
        self.board.clear()


class ExplorerTool:
    """Tab "Correspondence": heatmaps of a clicked pixel, for every admitted client."""

    title = "Correspondence"

    def __init__(self, db: Database, data_dir: Path, device: str = "auto") -> None:
        self.db = db
        self.data_dir = data_dir.resolve()
        self.service = service_for(db, self.data_dir, device)
        self._lock = threading.Lock()
        self.views: dict[int, ExplorerView] = {}

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        view = ExplorerView(client, tab, self)
        with self._lock:
            self.views[client.client_id] = view

    def detach(self, client_id: int) -> None:
        with self._lock:
            self.views.pop(client_id, None)

    def close(self) -> None:
        with self._lock:
            self.views.clear()
