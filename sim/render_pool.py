"""Camera rendering in worker processes, so two cameras render in parallel with each other and with physics.

Each worker builds the same station (same models, same body labels) with one camera, and renders it from the
plant positions the simulation sends. Images come back through shared memory, in a ring of `slots` buffers per
camera: up to `slots` renders may be in flight, so physics can run ahead of rendering (a recorder that does not
need the images to act writes each frame once its images are in). VTK's EGL contexts are bound to the thread that
made them, so rendering cannot simply move to a thread; separate processes avoid that.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any, cast

import numpy as np

from sim.scenario import Scenario


@dataclass(frozen=True)
class _Layout:
    height: int
    width: int

    @property
    def rgb_bytes(self) -> int:
        return self.height * self.width * 3

    @property
    def plane_bytes(self) -> int:
        return self.height * self.width * 2

    @property
    def total(self) -> int:
        return self.rgb_bytes + 2 * self.plane_bytes

    def views(self, buf: memoryview) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = self.height, self.width
        rgb = np.ndarray((h, w, 3), np.uint8, buf, 0)
        depth = np.ndarray((h, w), np.uint16, buf, self.rgb_bytes)
        label = np.ndarray((h, w), np.int16, buf, self.rgb_bytes + self.plane_bytes)
        return rgb, depth, label


def _image(diagram: Any, port: str, context: Any) -> np.ndarray:
    return np.asarray(cast(Any, diagram.GetOutputPort(port).Eval(context)).data)


def _worker(scenario_json: str, camera: str, shm_name: str, slots: int, threads: int, conn: Connection) -> None:
    # Runs in the child: a station with only this camera, rendering whatever positions arrive. The cores are
    # shared among the cameras' rasterizers: the processes run side by side, more threads would only contend.
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    from sim.simulation import _clean_depth
    from sim.station import build_station

    scenario = Scenario.model_validate_json(scenario_json)
    cam = next(c for c in scenario.cameras if c.name == camera)
    station = build_station(scenario.model_copy(update={"cameras": [cam], "render": True}))
    context = station.diagram.CreateDefaultContext()
    plant_context = station.plant.GetMyMutableContextFromRoot(context)
    shm = SharedMemory(name=shm_name)
    layout = _Layout(cam.height, cam.width)
    ring = [layout.views(shm.buf[i * layout.total : (i + 1) * layout.total]) for i in range(slots)]
    d = station.diagram
    conn.send("ready")
    try:
        while True:
            message = conn.recv()
            if message is None:
                break
            slot, positions = message
            rgb_out, depth_out, label_out = ring[slot]
            station.plant.SetPositions(plant_context, positions)
            rgb_out[...] = _image(d, f"{camera}_rgb", context)[:, :, :3]
            depth_out[...] = _clean_depth(np.array(_image(d, f"{camera}_depth_mm", context)[:, :, 0]))
            if scenario.render_labels:
                label_out[...] = _image(d, f"{camera}_label", context)[:, :, 0]
            conn.send("done")
    finally:
        del ring
        shm.close()


def _cores() -> int:
    # A job worker's share of the machine (server/job_runner.py sets OMP_NUM_THREADS), else all of it.
    return int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)


class RenderPool:
    """One rendering process per camera of `scenario`, with up to `slots` renders in flight."""

    def __init__(self, scenario: Scenario, slots: int = 3) -> None:
        if slots < 1:
            raise ValueError(f"slots must be at least 1, got {slots}")
        self.slots = slots
        ctx = mp.get_context("spawn")
        self._procs: list[Any] = []
        self._conns: list[Connection] = []
        self._shms: list[SharedMemory] = []
        self._layouts: list[_Layout] = []
        self.cameras = [c.name for c in scenario.cameras]
        payload = scenario.model_dump_json()
        self._labels = scenario.render_labels
        threads = max(1, _cores() // max(1, len(scenario.cameras)))
        try:
            for cam in scenario.cameras:
                layout = _Layout(cam.height, cam.width)
                shm = SharedMemory(create=True, size=slots * layout.total)
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker, args=(payload, cam.name, shm.name, slots, threads, child), daemon=True
                )
                proc.start()
                self._procs.append(proc)
                self._conns.append(parent)
                self._shms.append(shm)
                self._layouts.append(layout)
            for conn in self._conns:
                if conn.recv() != "ready":
                    raise RuntimeError("a render process failed to start")
        except BaseException:
            self.close()
            raise
        self._in_flight: deque[int] = deque()  # slots submitted and not yet collected, oldest first
        self._next_slot = 0

    @property
    def in_flight(self) -> int:
        """Renders submitted and not yet collected."""
        return len(self._in_flight)

    def submit(self, positions: np.ndarray) -> None:
        """Start rendering every camera at these plant positions (returns at once)."""
        if len(self._in_flight) >= self.slots:
            raise RuntimeError(f"{self.slots} renders already in flight: collect() one first")
        slot = self._next_slot
        for conn in self._conns:
            conn.send((slot, np.asarray(positions, float)))
        self._in_flight.append(slot)
        self._next_slot = (slot + 1) % self.slots

    def collect(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """Wait for the oldest submitted images: camera -> (rgb, depth_mm, label), copies the caller owns (label
        None when the scenario renders no labels)."""
        if not self._in_flight:
            raise RuntimeError("nothing submitted")
        slot = self._in_flight.popleft()
        out = {}
        for name, conn, shm, layout in zip(self.cameras, self._conns, self._shms, self._layouts, strict=True):
            if conn.recv() != "done":
                raise RuntimeError(f"render process of camera {name} failed")
            rgb, depth, label = layout.views(shm.buf[slot * layout.total : (slot + 1) * layout.total])
            out[name] = (rgb.copy(), depth.copy(), label.copy() if self._labels else None)
        return out

    def close(self) -> None:
        """Stop the processes and free the shared memory."""
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send(None)
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        for shm in self._shms:
            shm.close()
            shm.unlink()
        self._procs, self._conns, self._shms = [], [], []

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
