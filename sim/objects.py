"""Sizes of the task objects (they must match sim/models/*.sdf; tests/sim/test_models.py checks it)."""

from __future__ import annotations

# Extents (x, y, z) in metres of each object as it rests on the table, in its own frame (origin at the centre).
OBJECT_DIMENSIONS_M: dict[str, tuple[float, float, float]] = {
    "sugar_box": (0.175, 0.089, 0.038),
    "plate": (0.24, 0.24, 0.02),
}


def object_dimensions(name: str) -> tuple[float, float, float]:
    """Extents (x, y, z) of the object called `name`."""
    try:
        return OBJECT_DIMENSIONS_M[name]
    except KeyError:
        raise ValueError(f"unknown object {name!r}; known: {', '.join(OBJECT_DIMENSIONS_M)}") from None


def object_rest_height_m(name: str) -> float:
    """Height of the object's centre above the table when it rests flat."""
    return object_dimensions(name)[2] / 2.0
