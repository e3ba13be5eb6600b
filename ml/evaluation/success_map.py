"""Evaluation summaries as in Fig. 3 of Florence et al. 2019: success rates with Wilson intervals, success maps.

A success map puts one point per test rollout at its initial object configuration, coloured by the rollout's score
(0 for a success, down to -2 for a miss by two centimetres-plus-degrees), over the training configurations and their
convex hull, so one sees where a policy generalizes and where it extrapolates. Plot coordinates are (u, v) =
(yaw in degrees, y in centimetres), or (x in cm, y in cm) for a task whose objects are never turned.
"""

from __future__ import annotations

import io
import math
import operator
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from sim.atomic_io import atomic_write_bytes

SCORE_RANGE = (-2.0, 0.0)  # the colour scale of the paper's success maps
YAW_SPAN_MIN_DEG = 1e-3  # below this spread of yaws a task has no yaw variation and the map shows x instead
COLORMAP = "viridis"

_YAW_AXES = {"x": {"key": "yaw_deg", "label": "yaw (deg)"}, "y": {"key": "y", "label": "y (cm)"}}
_XY_AXES = {"x": {"key": "x", "label": "x (cm)"}, "y": {"key": "y", "label": "y (cm)"}}


def _field(item: Mapping[str, Any], key: str, what: str) -> Any:
    try:
        return item[key]
    except KeyError:
        raise ValueError(f"{what} has no {key!r}: {dict(item)!r}") from None


def _optional_float(value: Any) -> float | None:
    # None and NaN both mean "not measured"; JSON has no NaN.
    if value is None:
        return None
    f = float(value)
    return f if math.isfinite(f) else None


def _clipped_score(value: Any, index: int) -> float:
    score = float(value)
    if math.isnan(score):
        raise ValueError(f"rollout {index} has a NaN score")
    return min(SCORE_RANGE[1], max(SCORE_RANGE[0], score))


def _hull(uv: np.ndarray) -> list[list[float]]:
    """The closed convex hull polygon (counter-clockwise) of points uv (N, 2), or [] when it has no area."""
    if len(np.unique(uv, axis=0)) < 3:
        return []
    try:
        hull = ConvexHull(uv)
    except QhullError:  # collinear (or otherwise flat) configurations
        return []
    ring = [[float(u), float(v)] for u, v in uv[hull.vertices]]
    return [*ring, ring[0]]


def success_map_data(
    task: str, rollouts: Sequence[Mapping[str, Any]], train_configs: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The success map of `task` as a JSON-serializable dict, for the web page and for `success_map_png`.

    Args:
        rollouts: one dict per test rollout with `index`, `x`, `y` (object offset, m), `yaw_deg`, `success`,
            `score` (clipped here to [-2, 0]), `translation_error_m` and `rotation_error_deg` (float or None).
        train_configs: the training configurations, dicts with `x`, `y` (m) and `yaw_deg`.
    """
    yaws = [float(_field(r, "yaw_deg", "rollout")) for r in rollouts]
    yaws += [float(_field(c, "yaw_deg", "train config")) for c in train_configs]
    use_yaw = bool(yaws) and max(yaws) - min(yaws) >= YAW_SPAN_MIN_DEG

    def uv(config: Mapping[str, Any], what: str) -> tuple[float, float]:
        u = float(_field(config, "yaw_deg", what)) if use_yaw else 100.0 * float(_field(config, "x", what))
        return (u, 100.0 * float(_field(config, "y", what)))

    points = []
    for r in rollouts:
        index = operator.index(_field(r, "index", "rollout"))
        u, v = uv(r, f"rollout {index}")
        points.append(
            {
                "index": index,
                "u": u,
                "v": v,
                "success": bool(_field(r, "success", f"rollout {index}")),
                "score": _clipped_score(_field(r, "score", f"rollout {index}"), index),
                "translation_error_m": _optional_float(r.get("translation_error_m")),
                "rotation_error_deg": _optional_float(r.get("rotation_error_deg")),
                "x": float(_field(r, "x", f"rollout {index}")),
                "y": float(_field(r, "y", f"rollout {index}")),
                "yaw_deg": float(r["yaw_deg"]),
            }
        )
    train_uv = np.array([uv(c, "train config") for c in train_configs], dtype=float).reshape(-1, 2)  # (N, 2)
    return {
        "task": task,
        "axes": {axis: dict(spec) for axis, spec in (_YAW_AXES if use_yaw else _XY_AXES).items()},
        "points": points,
        "train": [{"u": float(u), "v": float(v)} for u, v in train_uv],
        "hull": _hull(train_uv),
        "score_range": list(SCORE_RANGE),
        "success_count": sum(p["success"] for p in points),
        "rollout_count": len(points),
    }


TITLE_LINE = 56  # characters that fit above the axes on one line


def _title(data: Mapping[str, Any], heading: str | None) -> str:
    """ "<heading>: success k/n (xx%)", the count on a second line when that is too long (an ensemble's method)."""
    k, n = data["success_count"], data["rollout_count"]
    rate = f" ({100.0 * k / n:.0f}%)" if n else ""
    heading = heading if heading is not None else str(data["task"])
    count = f"success {k}/{n}{rate}"
    one_line = f"{heading}: {count}"
    return one_line if len(one_line) <= TITLE_LINE else f"{heading}\n{count}"


def success_map_png(data: Mapping[str, Any], path: Path, title: str | None = None) -> Path:
    """Draw the success map `data` (from `success_map_data`) as a PNG written atomically to `path`; returns `path`.

    The title reads "<title or task>: success k/n (xx%)" (a long title gets the count on a second line).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # matplotlib only where a map is drawn
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)  # attaches itself to fig; no pyplot, no global backend
    ax = fig.add_subplot()
    vmin, vmax = data["score_range"]
    norm_ = Normalize(vmin=vmin, vmax=vmax)

    train = np.array([[t["u"], t["v"]] for t in data["train"]], dtype=float).reshape(-1, 2)  # (N, 2)
    if len(train):
        ax.scatter(train[:, 0], train[:, 1], marker="x", s=18, c="0.6", linewidths=1.0, label="training config")
    if data["hull"]:
        hull = np.asarray(data["hull"], dtype=float)
        ax.plot(hull[:, 0], hull[:, 1], linestyle="--", color="0.4", linewidth=1.0, label="training hull")

    for success, marker, edge, label in ((True, "o", "black", "success"), (False, "s", "red", "failure")):
        points = [p for p in data["points"] if p["success"] is success]
        if not points:
            continue
        ax.scatter(
            [p["u"] for p in points],
            [p["v"] for p in points],
            c=[p["score"] for p in points],
            cmap=COLORMAP,
            norm=norm_,
            marker=marker,
            s=36,
            edgecolors=edge,
            linewidths=0.6 if success else 1.2,
            label=label,
            zorder=3,
        )

    fig.colorbar(ScalarMappable(norm=norm_, cmap=COLORMAP), ax=ax, label="score (0 = success)")
    ax.set_xlabel(data["axes"]["x"]["label"])
    ax.set_ylabel(data["axes"]["y"]["label"])
    ax.set_title(_title(data, title))
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small")

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
