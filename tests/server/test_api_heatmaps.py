"""Correspondence heatmaps through the REST API, on a checkpoint written by a real (short) training run."""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.training import train_descriptors
from server.api.app import create_app
from server.db.models import Artifact
from server.schemas.job_configs import GenerateDemosConfig
from server.services.demos import generate_demos
from server.services.episode_sets import select_episodes
from server.services.heatmaps import service_for
from server.settings import Settings


@pytest.fixture(scope="module")
def heatmap_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, int, list[int]]]:
    root = tmp_path_factory.mktemp("heatmaps")
    settings = Settings(data_dir=root / "data", database_url=f"sqlite:///{root / 'vmc.db'}")
    with TestClient(create_app(settings)) as client:
        db = client.app.state.db  # type: ignore[attr-defined]
        demos = GenerateDemosConfig(task="reach_tr", episodes=2, resolution=(64, 48), seed=7)
        generate_demos(db, settings.data_dir, demos, "test")
        episodes = select_episodes(db, settings.data_dir, "reach_tr", "train")
        # Stride 8: at stride 32 a 40 x 30 image makes a 2 x 1 map whose rows are all alike, and which row is the
        # source pixel's best match would be left to rounding.
        config = DescriptorTrainingConfig(
            image_size=(40, 30), steps=3, backbone="resnet18", output_stride=8, pretrained="none", descriptor_dim=3
        )
        out = settings.data_dir / "jobs" / "manual"
        result = train_descriptors(config, [p for _, p in episodes], [], out)
        with db.write() as s:
            relative = Path(result["model_path"]).relative_to(settings.data_dir.resolve())
            artifact = Artifact(kind="descriptor_model", path=str(relative))
            s.add(artifact)
            s.flush()
            artifact_id = artifact.id
        yield client, artifact_id, [i for i, _ in episodes]


def test_heatmaps_round_trip(heatmap_client: tuple[TestClient, int, list[int]]) -> None:
    client, model, (first, second) = heatmap_client
    body = {
        "model_artifact_id": model,
        "source": {"episode_id": first, "frame": 2, "camera": "left", "u": 30, "v": 25},
        "targets": [
            {"episode_id": first, "frame": 2, "camera": "left"},
            {"episode_id": first, "frame": 2, "camera": "right"},
            {"episode_id": second, "frame": 4, "camera": "left"},
        ],
    }
    response = client.post("/api/v1/heatmaps", json=body)
    assert response.status_code == 200, response.text
    result = response.json()
    assert len(result["descriptor"]) == 3 and len(result["targets"]) == 3
    itself = result["targets"][0]
    assert itself["distance"] == pytest.approx(0.0, abs=1e-3)  # the source pixel is its own best match
    assert abs(itself["best_u"] - 30) <= 2 and abs(itself["best_v"] - 25) <= 2
    for target in result["targets"]:
        assert 0 <= target["best_u"] < 64 and 0 <= target["best_v"] < 48
        overlay = Image.open(io.BytesIO(base64.b64decode(target["overlay_png_base64"])))
        assert overlay.size == (40, 30)
        if target["point_W"] is not None:
            assert len(target["point_W"]) == 3 and -1.0 < target["point_W"][2] < 1.5
    service = service_for(client.app.state.db, client.app.state.settings.data_dir)  # type: ignore[attr-defined]
    hits = service.stats["memory_hits"]
    again = client.post("/api/v1/heatmaps", json={**body, "include_png": False}).json()
    assert service.stats["memory_hits"] >= hits + 4  # every image now comes from the cache
    assert again["targets"][1]["best_u"] == result["targets"][1]["best_u"]
    assert again["targets"][1]["overlay_png_base64"] is None
    picture = client.get(
        "/api/v1/descriptor-images",
        params={"model_artifact_id": model, "episode_id": second, "frame": 0, "camera": "right"},
    )
    assert picture.status_code == 200 and picture.headers["content-type"] == "image/png"
    assert np.asarray(Image.open(io.BytesIO(picture.content))).shape == (30, 40, 3)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"model_artifact_id": 999}, ["body", "model_artifact_id"]),
        (
            {"source": {"episode_id": 999, "frame": 0, "camera": "left", "u": 1, "v": 1}},
            ["body", "source", "episode_id"],
        ),
        ({"source": {"episode_id": 1, "frame": 9999, "camera": "left", "u": 1, "v": 1}}, ["body", "source", "frame"]),
        ({"source": {"episode_id": 1, "frame": 0, "camera": "top", "u": 1, "v": 1}}, ["body", "source", "camera"]),
        ({"source": {"episode_id": 1, "frame": 0, "camera": "left", "u": 640, "v": 1}}, ["body", "source", "u"]),
        ({"targets": []}, ["body", "targets"]),
    ],
)
def test_bad_heatmap_requests_are_4xx_naming_the_field(
    heatmap_client: tuple[TestClient, int, list[int]], change: dict, field: list[str]
) -> None:
    client, model, (first, _) = heatmap_client
    body = {
        "model_artifact_id": model,
        "source": {"episode_id": first, "frame": 0, "camera": "left", "u": 3, "v": 3},
        "targets": [{"episode_id": first, "frame": 1, "camera": "right"}],
        **change,
    }
    response = client.post("/api/v1/heatmaps", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == field
