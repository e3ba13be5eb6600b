"""Drawing the station for one client: a frame per body with its meshes, the target gizmo, the camera frusta.

Everything is client-scoped (`client.scene`), so that with a token nothing is shown before the gate opens.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np
import viser
import viser.transforms as vtf
from pydrake.math import RigidTransform, RotationMatrix

from server.viser_app.drake_geometry import BodyGeometry
from sim.station import CameraSpec

ROOT = "/station"
VIEW_EYE_W = (1.7, 0.9, 0.9)  # where a client's view starts: in front of the arm, looking at the table
VIEW_TARGET_W = (0.55, 0.0, 0.1)


def wxyz_xyz(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternion (w, x, y, z) and translation of a 4x4 pose."""
    return vtf.SO3.from_matrix(X[:3, :3]).wxyz, X[:3, 3].copy()


def rigid_transform(X: np.ndarray) -> RigidTransform:
    """A Drake pose from a 4x4 matrix."""
    return RigidTransform(RotationMatrix(X[:3, :3]), cast(Any, X[:3, 3]))


def pose_from(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """4x4 pose from a quaternion (w, x, y, z) and a translation."""
    X = np.eye(4)
    X[:3, :3] = vtf.SO3(np.asarray(wxyz, float)).as_matrix()
    X[:3, 3] = position
    return X


class StationScene:
    """One client's 3D view of the station."""

    def __init__(
        self,
        client: viser.ClientHandle,
        geometry: list[BodyGeometry],
        cameras: list[CameraSpec],
        on_gizmo: Callable[[np.ndarray], None],
    ) -> None:
        self.client = client
        self._frames: dict[str, viser.FrameHandle] = {}
        self._nodes: list[viser.SceneNodeHandle] = []
        self._build(geometry, cameras)
        client.camera.position = VIEW_EYE_W
        client.camera.look_at = VIEW_TARGET_W
        self.gizmo = client.scene.add_transform_controls(
            f"{ROOT}_target", scale=0.15, disable_sliders=True, depth_test=False
        )
        self._dragging = False

        @self.gizmo.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            self._dragging = event.phase != "end"
            on_gizmo(pose_from(self.gizmo.wxyz, self.gizmo.position))

    def _build(self, geometry: list[BodyGeometry], cameras: list[CameraSpec]) -> None:
        scene = self.client.scene
        for i, g in enumerate(geometry):
            if g.body not in self._frames:
                self._frames[g.body] = scene.add_frame(f"{ROOT}/{g.body}", show_axes=False)
            wxyz, xyz = wxyz_xyz(g.X_BG)
            self._nodes.append(scene.add_mesh_trimesh(f"{ROOT}/{g.body}/visual_{i}", g.mesh, wxyz=wxyz, position=xyz))
        for cam in cameras:
            wxyz, xyz = wxyz_xyz(cam.X_WC)
            fov = 2.0 * np.arctan2(cam.height / 2.0, cam.K[1, 1])
            self._nodes.append(
                scene.add_camera_frustum(
                    f"{ROOT}_cameras/{cam.name}",
                    fov=float(fov),
                    aspect=cam.width / cam.height,
                    scale=0.08,
                    color=(40, 120, 220),
                    wxyz=wxyz,
                    position=xyz,
                )
            )

    def rebuild(self, geometry: list[BodyGeometry], cameras: list[CameraSpec]) -> None:
        """Draw another station (the task changed)."""
        for node in [*self._nodes, *self._frames.values()]:
            node.remove()
        self._frames, self._nodes = {}, []
        self._build(geometry, cameras)

    def update(self, body_poses: dict[str, np.ndarray]) -> None:
        """Move every body to its world pose."""
        with self.client.atomic():
            for key, frame in self._frames.items():
                X = body_poses.get(key)
                if X is not None:
                    frame.wxyz, frame.position = wxyz_xyz(X)

    def move_gizmo(self, X_WE_target: np.ndarray) -> None:
        """Put the gizmo on the target, unless the user is dragging it."""
        if not self._dragging:
            self.gizmo.wxyz, self.gizmo.position = wxyz_xyz(X_WE_target)
