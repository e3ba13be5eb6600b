"""Images on a board in the 3D view: a grid of clickable image tiles, pixels from click rays, point clouds.

viser 1.1.1 has click events on scene nodes, not on GUI images, so every image a user clicks is a scene image
(`scene.add_image`). viser draws an image in its local xy plane with u along +x and v along +y (rows downwards),
seen from -z; a click on it arrives as a world ray, which `pixel_from_ray` intersects with that plane.

Each inspection tool draws into its own region of the world (`origin_W`), away from the teleop station at the
origin, so that tools sharing one client's scene do not overlap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import viser
import viser.transforms as vtf

from server.viser_app.scene import wxyz_xyz

TILE_WIDTH_M = 0.4
TILE_GAP_M = 0.06
# Board axes in world: image u along +y, image v along -z, the plane's normal along -x, so a viewer standing at +x
# looking towards -x (as the default teleop view does) sees every image upright and unmirrored.
R_WB = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class _Tile:
    handle: viser.ImageHandle
    label: viser.LabelHandle | None
    size_px: tuple[int, int]  # (width, height)
    X_WI: np.ndarray  # (4, 4) pose of the image plane


def tile_pose(origin_W: np.ndarray, col: int, row: int, aspect: float) -> np.ndarray:
    """Pose X_WI (4x4) of the tile at (col, row) of a board whose top-left tile's top-left corner is `origin_W`."""
    height = TILE_WIDTH_M / aspect
    row_height = TILE_WIDTH_M * 0.75 + TILE_GAP_M + 0.04  # rows are spaced for 4:3 images and a caption
    centre_B = np.array([col * (TILE_WIDTH_M + TILE_GAP_M) + TILE_WIDTH_M / 2, row * row_height + height / 2, 0.0])
    X = np.eye(4)
    X[:3, :3] = R_WB
    X[:3, 3] = np.asarray(origin_W, float) + R_WB @ centre_B
    return X


def pixel_from_ray(
    ray_origin_W: np.ndarray, ray_direction_W: np.ndarray, X_WI: np.ndarray, size_px: tuple[int, int]
) -> tuple[int, int] | None:
    """The pixel (u, v) of a `size_px` image drawn TILE_WIDTH_M wide at X_WI that the ray hits; None if it misses."""
    R, p = X_WI[:3, :3], X_WI[:3, 3]
    o_I = R.T @ (np.asarray(ray_origin_W, float) - p)
    d_I = R.T @ np.asarray(ray_direction_W, float)
    if abs(d_I[2]) < 1e-12:
        return None
    s = -o_I[2] / d_I[2]
    if s < 0:
        return None
    hit = o_I + s * d_I
    width, height = size_px
    render_h = TILE_WIDTH_M * height / width
    u = int(np.floor((hit[0] / TILE_WIDTH_M + 0.5) * width))
    v = int(np.floor((hit[1] / render_h + 0.5) * height))
    if not (0 <= u < width and 0 <= v < height):
        return None
    return u, v


def pixel_point_W(X_WI: np.ndarray, size_px: tuple[int, int], uv: tuple[float, float]) -> np.ndarray:
    """World point of the centre of pixel uv on the tile at X_WI (the inverse of `pixel_from_ray`)."""
    width, height = size_px
    render_h = TILE_WIDTH_M * height / width
    p_I = np.array([((uv[0] + 0.5) / width - 0.5) * TILE_WIDTH_M, ((uv[1] + 0.5) / height - 0.5) * render_h, 0.0])
    return X_WI[:3, :3] @ p_I + X_WI[:3, 3]


def screen_fraction(camera: viser.CameraHandle, p_W: np.ndarray) -> tuple[float, float]:
    """Where world point p_W appears in `camera`'s view, as fractions (0..1) of its width and height."""
    X_WC = np.eye(4)
    X_WC[:3, :3] = vtf.SO3(np.asarray(camera.wxyz, float)).as_matrix()  # OpenCV convention, +z forward
    X_WC[:3, 3] = camera.position
    p_C = np.linalg.inv(X_WC) @ np.append(np.asarray(p_W, float), 1.0)
    f = 0.5 / np.tan(camera.fov / 2.0)  # vertical fov; focal length in units of the image height
    aspect = camera.aspect
    x = 0.5 + f * p_C[0] / p_C[2] / aspect
    y = 0.5 + f * p_C[1] / p_C[2]
    return float(x), float(y)


def point_cloud_W(
    rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray, max_points: int = 40_000
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) and their colours (N, 3) uint8 of the pixels with a depth reading (subsampled)."""
    h, w = depth_mm.shape[:2]
    stride = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    keep = z > 0
    u, v, z = u[keep], v[keep], z[keep]
    p_C = (np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)) * z  # (3, N)
    p_W = (X_WC[:3, :3] @ p_C).T + X_WC[:3, 3]
    return p_W.astype(np.float32), rgb[v, u, :3].astype(np.uint8)


def pixel_to_W(depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray, uv: tuple[int, int]) -> np.ndarray | None:
    """The world point seen at pixel uv, or None without a depth reading."""
    z = float(depth_mm[uv[1], uv[0]]) / 1000.0
    if z <= 0:
        return None
    p_C = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0]) * z
    return X_WC[:3, :3] @ p_C + X_WC[:3, 3]


class ImageBoard:
    """One client's grid of image tiles under scene node `root`, placed at `origin_W`."""

    def __init__(self, client: viser.ClientHandle, root: str, origin_W: np.ndarray) -> None:
        self.client = client
        self.root = root
        self.origin_W = np.asarray(origin_W, float)
        self._tiles: dict[str, _Tile] = {}

    def show(
        self,
        key: str,
        image: np.ndarray,
        col: int,
        row: int,
        caption: str | None = None,
        format: Literal["png", "jpeg"] = "png",
    ) -> viser.ImageHandle:
        """Draw `image` (H, W, 3) uint8 at (col, row); an existing tile of the same size only gets new pixels.

        `caption` replaces the tile's caption; None keeps the one it has.
        """
        h, w = image.shape[:2]
        tile = self._tiles.get(key)
        X_WI = tile_pose(self.origin_W, col, row, w / h)
        if tile is not None and tile.size_px == (w, h) and np.allclose(tile.X_WI, X_WI):
            tile.handle.image = image
        else:
            if tile is not None:
                self.remove(key)
            wxyz, xyz = wxyz_xyz(X_WI)
            handle = self.client.scene.add_image(
                f"{self.root}/{key}",
                image,
                render_width=TILE_WIDTH_M,
                render_height=TILE_WIDTH_M * h / w,
                format=format,
                jpeg_quality=90 if format == "jpeg" else None,
                wxyz=wxyz,
                position=xyz,
                cast_shadow=False,
                receive_shadow=False,
            )
            tile = _Tile(handle, None, (w, h), X_WI)
            self._tiles[key] = tile
        if caption is not None:
            self.caption(key, caption)
        return tile.handle

    def caption(self, key: str, text: str | None) -> None:
        """Set (or remove, with None) the text drawn just above tile `key`."""
        tile = self._tiles[key]
        if text is None:
            if tile.label is not None:
                tile.label.remove()
                tile.label = None
            return
        if tile.label is not None:
            tile.label.text = text
            return
        top_left = pixel_point_W(tile.X_WI, tile.size_px, (-0.5, -0.5))
        tile.label = self.client.scene.add_label(
            f"{self.root}/{key}_caption",
            text,
            position=top_left + np.array([0.0, 0.0, 0.025]),
            anchor="bottom-left",
            font_size_mode="scene",
            font_scene_height=0.022,
        )

    def pose(self, key: str) -> np.ndarray:
        return self._tiles[key].X_WI

    def size(self, key: str) -> tuple[int, int]:
        return self._tiles[key].size_px

    def has(self, key: str) -> bool:
        return key in self._tiles

    def keys(self) -> list[str]:
        return list(self._tiles)

    def pixel(self, key: str, event: viser.SceneNodePointerEvent[viser.ImageHandle]) -> tuple[int, int] | None:
        """The pixel of tile `key` under a click."""
        tile = self._tiles[key]
        return pixel_from_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction), tile.X_WI, tile.size_px)

    def remove(self, key: str) -> None:
        tile = self._tiles.pop(key, None)
        if tile is None:
            return
        tile.handle.remove()
        if tile.label is not None:
            tile.label.remove()

    def clear(self, keep: tuple[str, ...] = ()) -> None:
        for key in [k for k in self._tiles if k not in keep]:
            self.remove(key)

    def look(self, cols: int, rows: int, left_m: float = 0.0) -> None:
        """Point the client's camera at the middle of a cols x rows board (and `left_m` more to its left), from far
        enough to see all of it."""
        width = cols * (TILE_WIDTH_M + TILE_GAP_M) + left_m
        height = rows * (TILE_WIDTH_M * 0.75 + TILE_GAP_M + 0.04)
        # aim a little right of the middle: the control panel covers the right of the canvas
        centre = self.origin_W + R_WB @ np.array([0.6 * width - left_m, height / 2, 0.0])
        distance = max(0.9, 1.05 * max(width / 1.3, height) / (2 * np.tan(np.deg2rad(25))))
        self.client.camera.up_direction = (0.0, 0.0, 1.0)
        self.client.camera.position = tuple(centre + np.array([distance, 0.0, 0.0]))
        self.client.camera.look_at = tuple(centre)
