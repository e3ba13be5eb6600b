"""The correspondence explorer in a real viser app: a client connects over the websocket as a browser does,
clicks a pixel on the source image, and sees heatmaps with best matches; descriptor sets picked by clicking are
artifacts that a real `train_policy` job takes."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from functools import partial
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import websockets.sync.client
from sqlalchemy import select

from server.bench.heatmap_click import ExplorerWorld, explorer_world, register_untrained_model
from server.db.models import Artifact, Job, JobStatus
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.services.descriptor_sets import load_descriptor_set
from server.viser_app.app import ViserApp
from server.viser_app.explorer_scene import SOURCE_TILE
from server.viser_app.explorer_tool import ExplorerTool
from server.viser_app.explorer_view import ExplorerView
from server.viser_app.image_board import pixel_point_W
from server.viser_app.inspection import inspection_tools
from tests.conftest import worker_env
from tests.server.test_serve import free_port
from tests.waiting import wait_for


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> ExplorerWorld:
    """Two expert episodes at 160x120 and an untrained descriptor model registered as a job's artifact."""
    return explorer_world(tmp_path_factory.mktemp("explorer"))


class SocketClient:
    """A viser client over the real websocket, speaking the browser's messages (no browser)."""

    def __init__(self, port: int) -> None:
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
        )
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # viser counts a client as connected once it reports its camera, as the browser does at once
        self.send(
            {
                "type": "ViewerCameraMessage",
                "wxyz": [1.0, 0.0, 0.0, 0.0],
                "position": [2.0, 0.0, 1.0],
                "fov": 0.9,
                "near": 0.01,
                "far": 100.0,
                "image_height": 900,
                "image_width": 1000,
                "look_at": [0.0, 0.0, 0.0],
                "up_direction": [0.0, 0.0, 1.0],
            }
        )

    def _drain(self) -> None:
        try:
            while True:
                self.ws.recv()
        except Exception:
            return

    def send(self, message: dict[str, object]) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def click_node(self, name: str, client_id: int, ray_origin: np.ndarray, ray_direction: np.ndarray) -> None:
        self.send(
            {
                "type": "SceneNodeClickMessage",
                "name": name,
                "instance_index": None,
                "ray_origin": [float(x) for x in ray_origin],
                "ray_direction": [float(x) for x in ray_direction],
                "screen_pos": [0.5, 0.5],
                "modifier": None,
                "owner": str(client_id),
            }
        )

    def set_value(self, handle: Any, value: object) -> None:
        """What the browser sends when the user changes a GUI input."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def press(self, handle: viser.GuiButtonHandle) -> None:
        """What the browser sends for a button click."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": True}})

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def app(world: ExplorerWorld) -> Iterator[ViserApp]:
    viser_app = ViserApp(world.settings, inspection_tools(world.settings, world.db), port=free_port())
    yield viser_app
    viser_app.close()


def explorer_of(app: ViserApp) -> ExplorerTool:
    tool = next(t for t in app.tools if isinstance(t, ExplorerTool))
    return tool


def connect(app: ViserApp) -> tuple[SocketClient, ExplorerView]:
    client = SocketClient(app.port)
    tool = explorer_of(app)
    wait_for(lambda: len(tool.views) == 1, "the explorer to attach the client")
    return client, next(iter(tool.views.values()))


def click_pixel(client: SocketClient, view: ExplorerView, u: int, v: int) -> None:
    """Click pixel (u, v) of the source tile with a ray from in front of the board, as the browser sends it."""
    X_WI = view.board.pose(SOURCE_TILE)
    target = pixel_point_W(X_WI, view.board.size(SOURCE_TILE), (u, v))
    eye = target + np.array([1.5, 0.2, 0.1])
    direction = (target - eye) / np.linalg.norm(target - eye)
    client.click_node(f"/explorer/board/{SOURCE_TILE}", view.client.client_id, eye, direction)


def test_a_click_on_the_source_image_shows_heatmaps_and_best_matches(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        first, second = world.episode_ids
        view.choose(first, frame=5, camera="left")
        assert view.state.source is not None and view.state.source.rgb.shape == (120, 160, 3)
        assert view.model_ids() == {"A": world.model_artifact_id}

        click_pixel(client, view, 80, 70)
        wait_for(lambda: view.state.last is not None, "the click's heatmaps")
        result = view.state.last
        assert result is not None
        assert (result.u, result.v) == (80, 70)  # the ray landed on the clicked pixel
        assert "**click 1**: pixel (80, 70) of left, frame 5" in view.readout.content
        (right,) = result.responses["A"].targets
        assert right.camera == "right" and right.frame == 5
        assert 0 <= right.best_u < 160 and 0 <= right.best_v < 120
        assert f"best match ({right.best_u}, {right.best_v})" in view.readout.content
        assert view.board.has("A_1")  # the heatmap tile of the other camera
        overlay = view.board._tiles["A_1"].handle.image
        assert overlay.shape == (120, 160, 3) and overlay.std() > 0
        assert result.source_point_W is not None and "cm from the clicked point in 3D" in view.readout.content

        # a frame of another episode as a target, through the panel's controls
        client.set_value(view.target_episode, next(e.label for e in view.state.episodes if e.episode_id == second))
        client.set_value(view.target_frame, 3)
        client.press(view.add_target)
        wait_for(lambda: view.state.last is not None and view.state.last.seq == 2, "the new target's heatmap")
        assert view.state.last is not None
        assert [t.text() for t in view.state.last.targets] == ["episode 1 frame 5 right", "episode 2 frame 3 left"]
        assert view.board.has("A_2") and "episode 2 frame 3 left: best match" in view.readout.content

        # the kernel width re-draws the same click; best matches do not depend on it
        before = view.board._tiles["A_1"].handle.image.copy()
        client.set_value(view.sigma, 0.1)
        wait_for(lambda: view.state.last is not None and view.state.last.seq == 3, "the narrower heatmap")
        assert view.state.last is not None and view.state.last.responses["A"].targets[0].best_u == right.best_u
        assert not np.array_equal(before, view.board._tiles["A_1"].handle.image)
    finally:
        client.close()


def test_two_checkpoints_side_by_side(app: ViserApp, world: ExplorerWorld) -> None:
    other_id, _ = register_untrained_model(world.db, world.settings.data_dir, world.episode_ids)
    client, view = connect(app)
    try:
        view.reload_lists()
        labels = {m.artifact_id: m.label for m in view.state.models}
        client.set_value(view.model_a, labels[world.model_artifact_id])
        client.set_value(view.model_b, labels[other_id])
        wait_for(lambda: set(view.model_ids()) == {"A", "B"}, "both models chosen")
        click_pixel(client, view, 40, 60)
        wait_for(lambda: view.state.last is not None and "B" in view.state.last.responses, "both heatmaps")
        assert view.board.has("A_1") and view.board.has("B_1")
        assert f"**B** {labels[other_id]}" in view.readout.content
        assert set(view._markers) >= {"A_right", "B_right"}  # both best matches drawn in the point cloud
    finally:
        client.close()


def test_a_second_click_on_the_same_images_comes_from_the_cache(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        view.choose(world.episode_ids[0], frame=2, camera="right")
        view.click(10, 10)
        hits = app_service_hits(view)
        view.click(100, 50)
        assert app_service_hits(view) >= hits + 2  # source and target descriptor images from memory
    finally:
        client.close()


def app_service_hits(view: ExplorerView) -> int:
    return view.service.stats["memory_hits"]


def clicked(view: ExplorerView, u: int, v: int) -> bool:
    """The view shows the heatmaps of pixel (u, v). Not a click count: the model change's own redraw, handled in
    viser's thread pool, may land after the click and draw it a second time."""
    last = view.state.last
    return last is not None and (last.u, last.v) == (u, v)


def picked(view: ExplorerView, count: int) -> bool:
    return len(view.picker.points) == count


def test_picked_descriptors_are_an_artifact_train_policy_takes(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        label = next(m.label for m in view.state.models if m.artifact_id == world.model_artifact_id)
        client.set_value(view.model_a, label)
        wait_for(lambda: view.model_ids()["A"] == world.model_artifact_id, "model A chosen")
        view.choose(world.episode_ids[0], frame=0, camera="left")
        for count, (u, v) in enumerate(((70, 80), (90, 75), (60, 90)), start=1):
            click_pixel(client, view, u, v)
            wait_for(partial(clicked, view, u, v), "the click")
            client.press(view.picker.add)
            wait_for(partial(picked, view, count), "the point added")
        assert view.picker.status.content.startswith("3 points: (70, 80), (90, 75), (60, 90)")
        client.press(view.picker.undo)
        wait_for(lambda: len(view.picker.points) == 2, "undo")
        client.set_value(view.picker.name, "two corners")
        client.press(view.picker.save)
        wait_for(lambda: view.picker.saved_artifact_id is not None, "the save")
        artifact_id = view.picker.saved_artifact_id
        assert artifact_id is not None
        assert f"artifact {artifact_id}" in view.picker.status.content
    finally:
        client.close()

    saved = load_descriptor_set(world.db, world.settings.data_dir, artifact_id)
    assert saved["pixels"] == [[70, 80], [90, 75]] and saved["name"] == "two corners"
    assert saved["reference"] == {"episode_id": world.episode_ids[0], "frame": 0, "camera": "left"}
    assert saved["model_artifact_id"] == world.model_artifact_id
    assert len(saved["descriptors"]) == 2 and len(saved["descriptors"][0]) == 16  # the cpu preset's D

    # a real train_policy job, run by a real worker, takes the set as its fixed descriptors
    config = {
        "task": "reach_tr",
        "representation": "dd_2d",
        "descriptor_mode": "fixed",
        "descriptor_job_id": world.model_job_id,
        "descriptor_set_artifact_id": artifact_id,
        "episode_ids": world.episode_ids,
        "held_out_episodes": 1,
        "steps": 3,
        "batch_size": 8,
        "int8_copy": False,  # tested in tests/ml/test_descriptor_int8.py
    }
    # ... and a job that names another descriptor model with the same set fails, saying why
    _, other_job_id = register_untrained_model(world.db, world.settings.data_dir, world.episode_ids)
    with world.db.write() as s:
        job_id = jobs.submit(s, JobCreate(kind="train_policy", config=config), BUILTIN).id
        mismatch_id = jobs.submit(
            s, JobCreate(kind="train_policy", config={**config, "descriptor_job_id": other_job_id}), BUILTIN
        ).id
    for _ in range(2):
        subprocess.run(
            [sys.executable, "-m", "server.cli", "worker", "--once"],
            env=worker_env(world.settings),
            check=True,
            timeout=600,
            stdout=subprocess.DEVNULL,
        )
    with world.db.read() as s:
        job = s.get(Job, job_id)
        assert job is not None
        assert job.status == JobStatus.succeeded, job.error
        result = dict(job.result or {})
        policy = s.scalars(select(Artifact).where(Artifact.job_id == job_id, Artifact.kind == "policy")).one()
        assert policy.meta["descriptor_set_artifact_id"] == artifact_id
        mismatch = s.get(Job, mismatch_id)
        assert mismatch is not None and mismatch.status == JobStatus.failed
        assert f"picked with descriptor model artifact {world.model_artifact_id}" in (mismatch.error or "")
    np.testing.assert_allclose(result["descriptor_set"], saved["descriptors"], rtol=1e-6)


def test_a_pick_from_another_image_is_refused_until_the_set_is_cleared(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        view.choose(world.episode_ids[0], frame=0, camera="left")
        view.click(70, 80)
        assert view.picker.add_clicked() is not None
        view.choose(world.episode_ids[0], frame=1, camera="left")
        view.click(70, 80)
        assert view.picker.add_clicked() is None
        assert "not added" in view.picker.status.content
        view.picker.clear_all()
        assert view.picker.add_clicked() is not None and len(view.picker.points) == 1
    finally:
        client.close()
