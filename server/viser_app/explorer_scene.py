"""What the correspondence explorer draws in its region of the 3D view: the frame's point cloud, one click's heatmap
tiles, the clicked pixel and best-match markers, and the readout that lists the matches."""

from __future__ import annotations

import base64
import io

import numpy as np
import viser
from PIL import Image

from server.viser_app.explorer_state import ClickResult, SourceImage, TargetRef
from server.viser_app.image_board import ImageBoard, pixel_point_W, point_cloud_W
from sim.episode_reader import EpisodeReader

ROOT = "/explorer"
ORIGIN_W = np.array([0.0, 5.0, 0.0])  # this tool's region of the world: the teleop station stands at the origin
BOARD_OFFSET = np.array([-0.6, -0.45, 1.35])  # top-left corner of the image board, from ORIGIN_W
# The point cloud (world coordinates) is drawn shifted so that the table stands left of the board, at its height.
CLOUD_OFFSET = np.array([-1.15, -1.2, 0.75])
CLOUD_WIDTH_M = 1.4  # room the cloud takes left of the board
SOURCE_TILE = "source"
MODEL_COLOURS = {"A": (230, 40, 40), "B": (40, 120, 240)}

Colour = tuple[int, int, int]


def decode_png(data_b64: str) -> np.ndarray:
    """(H, W, 3) uint8 of a base64 PNG."""
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(data_b64))).convert("RGB"))


def frame_cloud_W(reader: EpisodeReader, index: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Points and colours (world) of frame `index` from every camera that recorded depth; None if none did."""
    points, colours = [], []
    for cam in reader.camera_names():
        p = f"cameras/{cam}"
        if f"{p}/depth_mm" not in set(reader.keys()):
            continue
        f = reader.frame(index, [f"{p}/rgb", f"{p}/depth_mm", f"{p}/K", f"{p}/X_WC"])
        pts, cols = point_cloud_W(f[f"{p}/rgb"], f[f"{p}/depth_mm"], f[f"{p}/K"], f[f"{p}/X_WC"], 30_000)
        points.append(pts)
        colours.append(cols)
    if not points:
        return None
    return np.concatenate(points), np.concatenate(colours)


def add_cloud(client: viser.ClientHandle, points_W: np.ndarray, colours: np.ndarray) -> viser.PointCloudHandle:
    """The frame's point cloud, shifted to stand left of the board."""
    return client.scene.add_point_cloud(
        f"{ROOT}/cloud", points_W, colours, point_size=0.004, position=ORIGIN_W + CLOUD_OFFSET
    )


def show_heatmaps(board: ImageBoard, result: ClickResult) -> None:
    """One row of heatmap tiles per model, one column per target right of the source; older tiles go."""
    wanted = {SOURCE_TILE}
    for row, (name, response) in enumerate(result.responses.items()):
        for col, (target, answer) in enumerate(zip(result.targets, response.targets, strict=True), start=1):
            key = f"{name}_{col}"
            wanted.add(key)
            assert answer.overlay_png_base64 is not None
            caption = f"{name}: {target.text()} best ({answer.best_u}, {answer.best_v})"
            board.show(key, decode_png(answer.overlay_png_base64), col, row, caption, format="jpeg")
    board.clear(keep=tuple(wanted))


def pixel_marker_W(board: ImageBoard, u: int, v: int) -> np.ndarray:
    """Where the clicked pixel's marker goes: on the source tile, just in front of the board (towards the viewer)."""
    p_W = pixel_point_W(board.pose(SOURCE_TILE), board.size(SOURCE_TILE), (u, v))
    return p_W + np.array([0.004, 0.0, 0.0])


def _same_moment(target: TargetRef, src: SourceImage) -> bool:
    """The target was recorded with the source: the same world, the same point cloud."""
    return target.episode_id == src.episode.episode_id and target.frame == src.frame


def match_points_W(result: ClickResult, src: SourceImage) -> dict[str, tuple[np.ndarray, Colour]]:
    """Marker key -> (point in world, colour): the clicked point and each model's best matches at the same moment."""
    points: dict[str, tuple[np.ndarray, Colour]] = {}
    if result.source_point_W is not None:
        points["clicked"] = (result.source_point_W, (255, 255, 255))
    for name, response in result.responses.items():
        for target, answer in zip(result.targets, response.targets, strict=True):
            if _same_moment(target, src) and answer.point_W is not None:
                points[f"{name}_{target.camera}"] = (np.asarray(answer.point_W), MODEL_COLOURS.get(name, (240, 200, 0)))
    return points


def update_markers(
    client: viser.ClientHandle,
    markers: dict[str, viser.IcosphereHandle],
    points: dict[str, tuple[np.ndarray, Colour]],
) -> None:
    """Make `markers` (updated in place) show exactly `points`, in the shifted point cloud."""
    for key in [k for k in markers if k not in points]:
        markers.pop(key).remove()
    for key, (p_W, colour) in points.items():
        if key in markers:
            markers[key].position = tuple(ORIGIN_W + CLOUD_OFFSET + p_W)
        else:
            markers[key] = client.scene.add_icosphere(
                f"{ROOT}/marker_{key}", radius=0.008, color=colour, position=tuple(ORIGIN_W + CLOUD_OFFSET + p_W)
            )


def readout_text(result: ClickResult, src: SourceImage, model_labels: dict[str, str]) -> str:
    """The click's best matches in markdown; `model_labels` names each model (A, B) as its dropdown does."""
    lines = [f"**click {result.seq}**: pixel ({result.u}, {result.v}) of {src.camera}, frame {src.frame}"]
    for name, response in result.responses.items():
        lines.append(f"\n**{name}** {model_labels[name]}")
        for target, answer in zip(result.targets, response.targets, strict=True):
            line = f"- {target.text()}: best match ({answer.best_u}, {answer.best_v}), distance {answer.distance:.3f}"
            if _same_moment(target, src) and answer.point_W is not None and result.source_point_W is not None:
                error_cm = 100 * float(np.linalg.norm(np.asarray(answer.point_W) - result.source_point_W))
                line += f", {error_cm:.1f} cm from the clicked point in 3D"
            lines.append(line)
    return "\n".join(lines)
