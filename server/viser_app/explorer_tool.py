"""The correspondence explorer: click a pixel of a recorded image, see where the descriptor model finds that point.

Tab "Correspondence". The source image and the heatmaps lie on a board in the 3D view (viser clicks work on scene
images, see image_board.py), beside the point cloud of the source frame with the clicked point and its best match in
the other camera drawn in it. Heatmaps come from the heatmap service (server/services/heatmaps.py), whose caches
make a second click on the same images cost only the distance computation and the overlay.

Each client gets an `ExplorerView` (explorer_view.py: its controls and clicks), which holds an `ExplorerState`
(explorer_state.py) and draws with explorer_scene.py.
"""

from __future__ import annotations

import threading
from pathlib import Path

import viser

from server.db.engine import Database
from server.services.heatmaps import service_for
from server.viser_app.explorer_view import ExplorerView


class ExplorerTool:
    """Tab "Correspondence": heatmaps of a clicked pixel, for every admitted client."""

    title = "Correspondence"

    def __init__(self, db: Database, data_dir: Path, device: str = "auto") -> None:
        self.db = db
        self.data_dir = data_dir.resolve()
        self.service = service_for(db, self.data_dir, device)
        self._lock = threading.Lock()
        self.views: dict[int, ExplorerView] = {}

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        view = ExplorerView(client, tab, self)
        with self._lock:
            self.views[client.client_id] = view

    def detach(self, client_id: int) -> None:
        with self._lock:
            self.views.pop(client_id, None)

    def close(self) -> None:
        with self._lock:
            self.views.clear()
