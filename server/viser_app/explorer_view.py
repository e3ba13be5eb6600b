"""One client's correspondence explorer: its controls, what they choose (models, source image, targets), and a
click's round trip through the heatmap service, drawn by explorer_scene.py."""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import viser

from server.errors import ServiceError
from server.schemas.heatmaps import HeatmapRequest, HeatmapResponse, HeatmapSource, HeatmapTarget
from server.services.heatmaps import HeatmapService
from server.services.inspection_catalog import EpisodeChoice, descriptor_models, recorded_episodes
from server.viser_app.descriptor_pick_tool import DescriptorPickPanel
from server.viser_app.explorer_scene import (
    BOARD_OFFSET,
    CLOUD_WIDTH_M,
    ORIGIN_W,
    ROOT,
    SOURCE_TILE,
    add_cloud,
    frame_cloud_W,
    match_points_W,
    pixel_marker_W,
    readout_text,
    show_heatmaps,
    update_markers,
)
from server.viser_app.explorer_state import ClickResult, ExplorerState, TargetRef, read_source
from server.viser_app.gui_input import set_value
from server.viser_app.image_board import ImageBoard, pixel_to_W
from sim.episode_reader import EpisodeReader

if TYPE_CHECKING:
    from server.viser_app.explorer_tool import ExplorerTool

log = logging.getLogger("vmc.viser.explorer")

NONE = "none"
DEFAULT_SIGMA = 0.5  # the heatmap service's default kernel width


class ExplorerView:
    """One client's explorer: its controls, its board and point cloud, and what it last showed."""

    def __init__(self, client: viser.ClientHandle, tab: viser.GuiTabHandle, tool: ExplorerTool) -> None:
        self.client = client
        self.tool = tool
        self.service: HeatmapService = tool.service
        self.state = ExplorerState()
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
            cameras = reader.camera_names()  # those with images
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
            st.source = read_source(reader, choice, index, cam)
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
        cloud = frame_cloud_W(reader, index)
        for marker in self._markers.values():
            marker.remove()
        self._markers = {}
        if self._cloud is not None:
            self._cloud.remove()
            self._cloud = None
        if cloud is not None:
            self._cloud = add_cloud(self.client, *cloud)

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
        show_heatmaps(self.board, result)
        update_markers(self.client, self._markers, match_points_W(result, src))
        self.readout.content = self.readout_text(result)

    def _draw_pixel_marker(self, u: int, v: int) -> None:
        p_W = pixel_marker_W(self.board, u, v)
        if self._pixel_marker is None:
            self._pixel_marker = self.client.scene.add_icosphere(
                f"{ROOT}/clicked_pixel", radius=0.004, color=(255, 255, 255), position=tuple(p_W)
            )
        else:
            self._pixel_marker.position = tuple(p_W)
            self._pixel_marker.visible = True

    def readout_text(self, result: ClickResult) -> str:
        """The click's best matches in markdown, each model named by its dropdown label."""
        src = self.state.source
        assert src is not None
        ids = self.model_ids()
        labels = {
            name: next((m.label for m in self.state.models if m.artifact_id == ids[name]), name)
            for name in result.responses
        }
        return readout_text(result, src, labels)

    def close(self) -> None:
        self.board.clear()
