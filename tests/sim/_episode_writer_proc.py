"""Writer process for the episode store's crash tests; the tests kill it or let it die without cleanup.

Frame i holds the value i in every array, so a reader can tell a whole frame from a torn one. After each commit
the process prints the committed frame count on its own line.

    python _episode_writer_proc.py FINAL_PATH [--frames N] [--sleep-s S]

With ``--frames N`` it stops after N frames and exits with ``os._exit`` (no finalize, no cleanup: a crash);
without it, it appends until killed.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from sim.episode_writer import EpisodeWriter

HEIGHT, WIDTH = 96, 128


def make_frame(i: int) -> dict[str, np.ndarray | float]:
    """Frame ``i``: every element of every array equals ``i`` (the images modulo their dtype's range)."""
    frame: dict[str, np.ndarray | float] = {"time": float(i)}
    for camera in ("left", "right"):
        frame[f"cameras/{camera}/rgb"] = np.full((HEIGHT, WIDTH, 3), i % 256, np.uint8)
        frame[f"cameras/{camera}/depth_mm"] = np.full((HEIGHT, WIDTH), i, np.uint16)
        frame[f"cameras/{camera}/K"] = np.full((3, 3), i, np.float64)
        frame[f"cameras/{camera}/X_WC"] = np.full((4, 4), i, np.float64)
    frame["o_robot"] = np.full(13, i, np.float64)
    frame["action"] = np.full(7, i, np.float64)
    return frame


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("final_path", type=Path)
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--sleep-s", type=float, default=0.0)
    args = parser.parse_args()
    writer = EpisodeWriter.create(args.final_path, {"task": "crash_test"})
    print("started", flush=True)
    frames = range(args.frames) if args.frames is not None else itertools.count()
    for i in frames:
        print(writer.append(make_frame(i)), flush=True)
        time.sleep(args.sleep_s)
    os._exit(3)


if __name__ == "__main__":
    main()
