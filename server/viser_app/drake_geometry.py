"""The station's illustration geometry as trimesh meshes per body, and the bodies' world poses (no viser here)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from pydrake.geometry import Box, Capsule, Cylinder, Ellipsoid, Mesh, Role, Sphere
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, RigidBody

from sim.robot import Robot

DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)


@dataclass(frozen=True)
class BodyGeometry:
    """One visual of one body: a mesh in the body's frame B."""

    body: str  # body key, see `body_key`
    name: str
    mesh: trimesh.Trimesh
    X_BG: np.ndarray  # (4, 4) pose of the geometry in the body frame


def body_key(plant: MultibodyPlant, body: RigidBody) -> str:
    """A name unique in the plant: `<model instance>/<body>`."""
    return f"{plant.GetModelInstanceName(body.model_instance())}/{body.name()}"


def _mesh_for(shape: Any) -> trimesh.Trimesh | None:
    if isinstance(shape, Box):
        return trimesh.creation.box(extents=(shape.width(), shape.depth(), shape.height()))
    if isinstance(shape, Cylinder):
        return trimesh.creation.cylinder(radius=shape.radius(), height=shape.length(), sections=24)
    if isinstance(shape, Sphere):
        return trimesh.creation.icosphere(subdivisions=2, radius=shape.radius())
    if isinstance(shape, Capsule):
        return trimesh.creation.capsule(height=shape.length(), radius=shape.radius())
    if isinstance(shape, Ellipsoid):
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        sphere.apply_scale((shape.a(), shape.b(), shape.c()))
        return sphere
    if isinstance(shape, Mesh):
        source = shape.source()
        if not source.is_path():
            return None
        loaded = trimesh.load(str(source.path()), force="mesh")  # keeps the OBJ's texture
        assert isinstance(loaded, trimesh.Trimesh)
        loaded.apply_scale(np.asarray(shape.scale3(), float))
        return loaded
    return None


def station_geometry(sim: Robot) -> list[BodyGeometry]:
    """Every illustration geometry of the station, coloured as Drake's illustration properties say."""
    plant = sim.station.plant
    inspector = sim.station.scene_graph.model_inspector()
    out: list[BodyGeometry] = []
    for geometry_id in inspector.GetAllGeometryIds(Role.kIllustration):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(geometry_id))
        mesh = _mesh_for(inspector.GetShape(geometry_id))
        if body is None or mesh is None:
            continue
        props = inspector.GetIllustrationProperties(geometry_id)
        rgba: Any = props.GetPropertyOrDefault("phong", "diffuse", None) if props is not None else None
        if rgba is not None or not isinstance(mesh.visual, trimesh.visual.TextureVisuals):
            colour = (rgba.r(), rgba.g(), rgba.b(), rgba.a()) if rgba is not None else DEFAULT_RGBA
            mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.array(colour) * 255)
        X_BG = np.asarray(inspector.GetPoseInFrame(geometry_id).GetAsMatrix4(), float)
        out.append(BodyGeometry(body_key(plant, body), inspector.GetName(geometry_id), mesh, X_BG))
    return out


def body_poses(sim: Robot) -> dict[str, np.ndarray]:
    """World pose X_WB (4x4) of every body that has geometry to draw, by body key."""
    plant = sim.station.plant
    context = plant.GetMyContextFromRoot(sim.context)
    poses: dict[str, np.ndarray] = {}
    for i in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        if body.index() == plant.world_body().index():
            continue
        poses[body_key(plant, body)] = np.asarray(plant.EvalBodyPoseInWorld(context, body).GetAsMatrix4(), float)
    return poses
