"""Rollout replay in a real viser app, driven over the websocket as a browser does: the arm and object are posed
as recorded, the camera images are on the board, the time slider scrubs and play runs to the end."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from server.bench.heatmap_click import ExplorerWorld, explorer_world
from server.viser_app.app import ViserApp
from server.viser_app.inspection import inspection_tools
from server.viser_app.replay_tool import ORIGIN_W, ReplayTool, ReplayView
from sim.episode_reader import EpisodeReader
from tests.server.test_serve import free_port
from tests.server.test_viser_explorer import SocketClient, wait_for


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> ExplorerWorld:
    return explorer_world(tmp_path_factory.mktemp("replay"))


@pytest.fixture
def app(world: ExplorerWorld) -> Iterator[ViserApp]:
    viser_app = ViserApp(world.settings, inspection_tools(world.settings, world.db), port=free_port())
    yield viser_app
    viser_app.close()


def connect(app: ViserApp) -> tuple[SocketClient, ReplayView]:
    client = SocketClient(app.port)
    tool = next(t for t in app.tools if isinstance(t, ReplayTool))
    wait_for(lambda: len(tool.views) == 1, "the replay tool to attach the client", timeout_s=120)
    return client, next(iter(tool.views.values()))


def test_the_replayed_arm_and_object_are_where_the_recording_says(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        episode = world.episode_ids[0]
        view.choose(episode)
        rec = view.recording
        assert rec is not None and rec.episode.episode_id == episode
        reader = EpisodeReader(world.settings.data_dir / rec.episode.store_path)
        assert rec.frame_count == reader.frame_count > 5
        assert rec.cameras == ["left", "right"] and view.board.has("left") and view.board.has("right")
        station = next(t for t in app.tools if isinstance(t, ReplayTool)).station(rec.episode.task)
        X_WE = reader.array("X_WE")
        X_WO = reader.array("ground_truth/X_WO")
        q = reader.array("q")
        width = reader.array("gripper_width_m").reshape(reader.frame_count, -1)[:, 0]
        for t in (0, rec.frame_count // 2, rec.frame_count - 1):
            station.poses(q[t], float(width[t]), X_WO[t])
            np.testing.assert_allclose(station.sim.hand_pose().GetAsMatrix4(), X_WE[t], atol=1e-6)
            object_key = next(k for k in rec.poses[t] if k.endswith(station.sim.station.object_body.name()))
            np.testing.assert_allclose(rec.poses[t][object_key], X_WO[t], atol=1e-9)
        # the drawn hand moves over the episode (the expert reaches for the object)
        hand_key = next(k for k in rec.poses[0] if k.startswith("wsg"))
        moved = np.linalg.norm(rec.poses[-1][hand_key][:3, 3] - rec.poses[0][hand_key][:3, 3])
        assert moved > 0.02
        view.show(rec.frame_count - 1)
        drawn = np.asarray(view._frames[hand_key].position)
        np.testing.assert_allclose(drawn, rec.poses[-1][hand_key][:3, 3], atol=1e-6)
        assert view._nodes[0].position is not None and np.allclose(view._nodes[0].position, ORIGIN_W)
        assert (
            "success" in view.readout.content
            and f"frame {rec.frame_count} of {rec.frame_count}" in view.readout.content
        )
    finally:
        client.close()


def test_the_time_slider_scrubs_and_play_runs_to_the_end(app: ViserApp, world: ExplorerWorld) -> None:
    client, view = connect(app)
    try:
        view.choose(world.episode_ids[1])
        rec = view.recording
        assert rec is not None
        before = view.board._tiles["left"].handle.image.copy()
        client.set_value(view.time, 7)
        wait_for(lambda: view.index == 7, "the slider to move the replay")
        assert f"frame 8 of {rec.frame_count}, t = {rec.times_s[7]:.2f} s" in view.readout.content
        assert not np.array_equal(before, view.board._tiles["left"].handle.image)  # the arm moved in the image

        client.set_value(view.speed, 4.0)
        client.press(view.play)
        wait_for(lambda: view.play.label == "pause", "play to start")
        wait_for(lambda: view.index == rec.frame_count - 1, "play to reach the last frame", timeout_s=120)
        wait_for(lambda: view.play.label == "play", "play to stop at the end")
        assert view.time.value == rec.frame_count - 1
    finally:
        client.close()
