"""Picking a fixed descriptor set by clicking points on a reference image (a folder of the explorer's tab).

Each "add" takes the descriptor of the last clicked pixel under model A (the explorer's heatmap answer holds it).
"save" writes a `descriptor_set` artifact (server/services/descriptor_sets.py) whose id goes into a
`train_policy` config as `descriptor_set_artifact_id`, with `descriptor_job_id` naming the same model's job.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import viser
from PIL import Image, ImageDraw

from server.errors import ServiceError
from server.services.descriptor_sets import PickedPoint, save_descriptor_set

if TYPE_CHECKING:
    from server.viser_app.explorer_state import ClickResult
    from server.viser_app.explorer_view import ExplorerView


@dataclass(frozen=True)
class _Reference:
    model_artifact_id: int
    episode_id: int
    frame: int
    camera: str


class DescriptorPickPanel:
    """The "descriptor set" folder: add clicked points, undo, clear, save as an artifact."""

    def __init__(self, gui: viser.GuiApi, view: ExplorerView) -> None:
        self.view = view
        self.points: list[PickedPoint] = []
        self.reference: _Reference | None = None
        self.saved_artifact_id: int | None = None
        self._last: ClickResult | None = None
        with gui.add_folder("descriptor set", expand_by_default=False):
            gui.add_markdown(
                "Click a point on the object, then **add**; repeat (the paper uses 16). All points come from one "
                "image and model A. **save** makes an artifact for `train_policy`'s `descriptor_set_artifact_id`."
            )
            self.add = gui.add_button("add the clicked point")
            self.undo = gui.add_button("remove the last point")
            self.clear = gui.add_button("clear the set")
            self.name = gui.add_text("set name", initial_value="")
            self.save = gui.add_button("save descriptor set")
            self.status = gui.add_markdown("no points picked")
        self.add.on_click(lambda _e: self._guard(self.add_clicked))
        self.undo.on_click(lambda _e: self._guard(self.remove_last))
        self.clear.on_click(lambda _e: self._guard(self.clear_all))
        self.save.on_click(lambda _e: self._guard(self.save_set))

    def _guard(self, fn: object) -> None:
        try:
            fn()  # type: ignore[operator]
        except ServiceError as exc:
            self.status.content = f"**error:** {exc}"

    def on_click(self, result: ClickResult) -> None:
        """The explorer showed a click: it is the one "add" takes."""
        self._last = result

    def _reference_of(self, result: ClickResult) -> _Reference:
        src = self.view.state.source
        assert src is not None
        return _Reference(self.view.model_ids()["A"], src.episode.episode_id, src.frame, src.camera)

    def add_clicked(self) -> PickedPoint | None:
        """Add the last clicked pixel's descriptor (model A) to the set."""
        result = self._last
        if result is None or "A" not in result.responses or self.view.state.source is None:
            self.status.content = "click a pixel on the source image first"
            return None
        reference = self._reference_of(result)
        if self.reference is not None and reference != self.reference:
            self.status.content = (
                "**not added:** the set's points come from one image and one model "
                f"(episode {self.reference.episode_id} frame {self.reference.frame} {self.reference.camera}, "
                f"model #{self.reference.model_artifact_id}); clear the set to start another"
            )
            return None
        point = PickedPoint(result.u, result.v, list(result.responses["A"].descriptor))
        self.reference = reference
        self.points.append(point)
        self._changed()
        return point

    def remove_last(self) -> None:
        if self.points:
            self.points.pop()
        if not self.points:
            self.reference = None
        self._changed()

    def clear_all(self) -> None:
        self.points, self.reference = [], None
        self._changed()

    def save_set(self) -> int | None:
        """Save the picked points as a `descriptor_set` artifact; returns its id."""
        if self.reference is None or not self.points:
            self.status.content = "no points to save: click and add some first"
            return None
        ref = self.reference
        artifact_id = save_descriptor_set(
            self.view.tool.db,
            self.view.tool.data_dir,
            ref.model_artifact_id,
            {"episode_id": ref.episode_id, "frame": ref.frame, "camera": ref.camera},
            self.points,
            self.name.value,
        )
        self.saved_artifact_id = artifact_id
        job = next((m for m in self.view.state.models if m.artifact_id == ref.model_artifact_id), None)
        job_text = f" (model: {job.label})" if job is not None else ""
        self.status.content = (
            f"saved descriptor set **artifact {artifact_id}** ({len(self.points)} points){job_text}: train with "
            f'`"descriptor_set_artifact_id": {artifact_id}` and that model\'s `descriptor_job_id`'
        )
        return artifact_id

    def _changed(self) -> None:
        pixels = ", ".join(f"({p.u}, {p.v})" for p in self.points)
        self.status.content = f"{len(self.points)} points: {pixels}" if self.points else "no points picked"
        self.view.redraw_source()

    def decorate(self, rgb: np.ndarray, episode_id: int, frame: int, camera: str) -> np.ndarray:
        """The source image with the picked points numbered on it, when it is the set's reference image."""
        ref = self.reference
        if ref is None or (ref.episode_id, ref.frame, ref.camera) != (episode_id, frame, camera):
            return rgb
        picture = Image.fromarray(np.ascontiguousarray(rgb))
        draw = ImageDraw.Draw(picture)
        r = max(2, min(picture.size) // 60)
        for i, p in enumerate(self.points, start=1):
            draw.ellipse((p.u - r, p.v - r, p.u + r, p.v + r), fill=(255, 220, 0), outline=(0, 0, 0))
            draw.text((p.u + r + 1, p.v - 2 * r), str(i), fill=(255, 255, 0))
        return np.asarray(picture)
