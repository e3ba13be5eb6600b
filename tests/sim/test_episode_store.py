"""Episode store on real zarr groups in tmp_path: round trips, validation, crash recovery, atomic writes."""

from __future__ import annotations

import json
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from queue import Empty, Queue
from typing import Any

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sim.atomic_io import atomic_open, atomic_write_bytes, atomic_write_json, atomic_write_text
from sim.episode_format import SCHEMA_VERSION, EpisodeBusyError, EpisodeFormatError, partial_path_for
from sim.episode_reader import EpisodeReader
from sim.episode_recovery import find_partials, recover_partial, recover_partials
from sim.episode_writer import EpisodeWriter, write_episode
from tests.sim._episode_writer_proc import make_frame

WRITER_PROC = Path(__file__).with_name("_episode_writer_proc.py")


def two_camera_frame(i: int, h: int = 24, w: int = 32) -> dict[str, np.ndarray | float]:
    """A frame shaped like the simulator's, with content that differs per frame and camera."""
    rng = np.random.default_rng(i)
    frame: dict[str, np.ndarray | float] = {"time": 0.05 * i}
    for c, camera in enumerate(("left", "right")):
        frame[f"cameras/{camera}/rgb"] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        frame[f"cameras/{camera}/depth_mm"] = rng.integers(0, 5000, (h, w), dtype=np.uint16)
        frame[f"cameras/{camera}/K"] = np.array([[500.0 + c, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]])
        X_WC = np.eye(4)
        X_WC[:3, 3] = [0.1 * i, c, 1.0]
        frame[f"cameras/{camera}/X_WC"] = X_WC
    frame["o_robot"] = rng.normal(size=13)
    frame["action"] = rng.normal(size=7)
    return frame


def assert_frame_equal(actual: dict[str, np.ndarray], expected: dict[str, np.ndarray | float]) -> None:
    assert sorted(actual) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(actual[key], value, err_msg=key)


def test_round_trip_two_cameras(tmp_path: Path) -> None:
    n = 70  # crosses the 64-frame chunk and capacity boundaries
    frames = [two_camera_frame(i) for i in range(n)]
    with EpisodeWriter.create(tmp_path / "ep_000001.zarr", {"task": "push_box", "seed": 7}) as writer:
        for frame in frames:
            writer.append(frame)
        path = writer.finalize({"success": True})

    reader = EpisodeReader(path)
    assert len(reader) == reader.frame_count == n
    assert reader.attrs["schema_version"] == SCHEMA_VERSION == 2
    assert reader.attrs["complete"] is True
    assert reader.attrs["frame_count"] == n
    assert (reader.attrs["task"], reader.attrs["seed"], reader.attrs["success"]) == ("push_box", 7, True)
    assert reader.keys() == sorted(frames[0])
    assert reader.camera_names() == ["left", "right"]
    for i in (0, 1, 63, 64, n - 1):
        assert_frame_equal(reader.frame(i), frames[i])
    assert_frame_equal(reader.frame(-1), frames[-1])
    for key in frames[0]:
        np.testing.assert_array_equal(reader.array(key), np.stack([np.asarray(f[key]) for f in frames]))
    assert reader.array("cameras/left/rgb").dtype == np.uint8
    assert reader.array("cameras/left/depth_mm").dtype == np.uint16
    assert reader.array("time").shape == (n,)

    geometry = reader.camera_geometry("right", 5)
    np.testing.assert_array_equal(geometry.K, frames[5]["cameras/right/K"])
    np.testing.assert_array_equal(geometry.X_WC, frames[5]["cameras/right/X_WC"])

    group = zarr.open_group(path, mode="r")
    rgb, packed = group["cameras/left/rgb"], group["_packed/float64"]
    assert isinstance(rgb, zarr.Array) and isinstance(packed, zarr.Array)
    assert rgb.shape == (n, 24, 32, 3) and rgb.chunks == (1, 24, 32, 3)  # one image per chunk
    # the small float arrays of a frame share one row (one write per frame), chunked along time and trimmed
    assert packed.shape[0] == n and packed.chunks[0] == 64
    assert "o_robot" not in group
    assert group.metadata.zarr_format == 3


def test_finalize_renames_partial(tmp_path: Path) -> None:
    final = tmp_path / "ep_000012.zarr"
    writer = EpisodeWriter.create(final)
    writer.append(two_camera_frame(0))
    assert writer.path == partial_path_for(final) == tmp_path / "ep_000012.zarr.partial"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep_000012.zarr.partial"]
    assert writer.finalize() == final
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep_000012.zarr"]
    assert not any(p.name.endswith(".lock") for p in final.rglob("*"))
    with pytest.raises(FileExistsError):
        EpisodeWriter.create(final)
    with pytest.raises(RuntimeError, match="already finalized"):
        writer.append(two_camera_frame(1))


def test_abort_and_exception_discard_the_partial(tmp_path: Path) -> None:
    writer = EpisodeWriter.create(tmp_path / "a.zarr")
    writer.append(two_camera_frame(0))
    writer.abort()
    with pytest.raises(RuntimeError, match="boom"), EpisodeWriter.create(tmp_path / "b.zarr") as writer:
        writer.append(two_camera_frame(0))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def _wrong_shape(frame: dict) -> None:
    frame["cameras/left/rgb"] = frame["cameras/left/rgb"][:-1]


def _missing_key(frame: dict) -> None:
    del frame["cameras/right/depth_mm"]


def _new_key(frame: dict) -> None:
    frame["cameras/left/mask"] = np.zeros((24, 32), np.uint8)


def _unsafe_dtype(frame: dict) -> None:
    frame["cameras/left/depth_mm"] = frame["cameras/left/depth_mm"].astype(np.float32)


@pytest.mark.parametrize(
    ("corrupt", "key"),
    [
        (_wrong_shape, "cameras/left/rgb"),
        (_missing_key, "cameras/right/depth_mm"),
        (_new_key, "cameras/left/mask"),
        (_unsafe_dtype, "cameras/left/depth_mm"),
    ],
)
def test_bad_frame_raises_and_keeps_earlier_frames(tmp_path: Path, corrupt, key: str) -> None:
    frames = [two_camera_frame(i) for i in range(3)]
    writer = EpisodeWriter.create(tmp_path / "ep.zarr")
    for frame in frames:
        writer.append(frame)
    bad = two_camera_frame(3)
    corrupt(bad)
    with pytest.raises(ValueError, match=key):
        writer.append(bad)
    assert writer.frame_count == 3
    reader = EpisodeReader(writer.finalize())
    assert len(reader) == 3
    for i, frame in enumerate(frames):
        assert_frame_equal(reader.frame(i), frame)


def test_safe_casts_are_accepted(tmp_path: Path) -> None:
    frames: list[dict[str, Any]] = [
        {"a": np.zeros(2, np.float64), "b": np.zeros(2, np.uint16), "t": 0.0, "n": np.int16(0)},
        {"a": [3, 4], "b": np.ones(2, np.uint8), "t": 1, "n": 7},
    ]
    reader = EpisodeReader(write_episode(tmp_path / "ep.zarr", frames))
    second = reader.frame(1)
    np.testing.assert_array_equal(second["a"], [3.0, 4.0])
    assert (second["b"].dtype, second["t"].dtype, second["n"].dtype) == (np.uint16, np.float64, np.int16)
    assert (second["t"], second["n"]) == (1.0, 7)


def test_first_frame_and_attrs_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="reserved"):
        EpisodeWriter.create(tmp_path / "a.zarr", {"frame_count": 3})
    with pytest.raises(ValueError, match="JSON"):
        EpisodeWriter.create(tmp_path / "b.zarr", {"when": object()})
    with EpisodeWriter.create(tmp_path / "c.zarr") as writer:
        with pytest.raises(ValueError, match="'cameras/left'"):
            writer.append({"cameras/left": np.zeros(1), "cameras/left/rgb": np.zeros(1)})
        with pytest.raises(ValueError, match="'name'"):
            writer.append({"name": np.array(["text"])})
    assert list(tmp_path.iterdir()) == []  # nothing written, so the context manager discarded it


def test_reader_on_partial_sees_committed_frames_only(tmp_path: Path) -> None:
    writer = EpisodeWriter.create(tmp_path / "ep.zarr")
    for i in range(5):
        writer.append(make_frame(i))
    reader = EpisodeReader(writer.path)
    assert len(reader) == 5 and reader.attrs["complete"] is False
    assert reader.array("o_robot").shape == (5, 13)  # not the preallocated capacity
    with pytest.raises(IndexError):
        reader.frame(5)
    assert reader.frame(-1)["action"][0] == 4
    for i in range(5, 70):
        writer.append(make_frame(i))
    assert len(reader) == 5  # a snapshot until refreshed
    reader.refresh()
    assert len(reader) == 70 and reader.frame(69)["cameras/left/depth_mm"][0, 0] == 69
    writer.abort()


def test_reader_rejects_missing_and_foreign_paths(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        EpisodeReader(tmp_path / "nope.zarr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EpisodeFormatError):
        EpisodeReader(tmp_path / "empty")
    zarr.open_group(tmp_path / "plain.zarr", mode="w")
    with pytest.raises(EpisodeFormatError, match="schema_version"):
        EpisodeReader(tmp_path / "plain.zarr")
    reader = EpisodeReader(write_episode(tmp_path / "ep.zarr", [make_frame(0)]))
    with pytest.raises(IndexError):
        reader.frame(-2)
    with pytest.raises(KeyError, match="top"):
        reader.camera_geometry("top", 0)
    with pytest.raises(KeyError, match="nope"):
        reader.array("nope")


def _read_lines(stream, lines: Queue) -> None:
    for line in stream:
        lines.put(line.strip())


def test_sigkilled_writer_is_recovered_to_its_last_whole_frame(tmp_path: Path) -> None:
    final = tmp_path / "episodes" / "ep_000003.zarr"
    proc = subprocess.Popen(
        [sys.executable, str(WRITER_PROC), str(final), "--sleep-s", "0.002"], stdout=subprocess.PIPE, text=True
    )
    lines: Queue[str] = Queue()
    threading.Thread(target=_read_lines, args=(proc.stdout, lines), daemon=True).start()
    last_count, seen_live = 0, False
    deadline = time.monotonic() + 60
    try:
        while last_count < 12 and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1)
            except Empty:
                assert proc.poll() is None, "writer process died"
                continue
            if line.isdigit():
                last_count = int(line)
            if last_count >= 5 and not seen_live:  # a reader on the live partial sees whole frames only
                live = EpisodeReader(partial_path_for(final))
                assert len(live) >= 5
                assert live.frame(len(live) - 1)["o_robot"][0] == len(live) - 1
                with pytest.raises(EpisodeBusyError):
                    recover_partial(partial_path_for(final))
                seen_live = True
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    while not lines.empty():  # counts printed between our last read and the kill
        line = lines.get()
        last_count = int(line) if line.isdigit() else last_count
    assert last_count >= 12 and seen_live

    assert find_partials(tmp_path) == [partial_path_for(final)]
    result = recover_partial(partial_path_for(final))
    assert result.status == "recovered", result.reason
    assert result.path == final and not partial_path_for(final).exists()
    assert last_count <= result.frame_count <= last_count + 1  # at most the frame being written is lost
    reader = EpisodeReader(final)
    assert len(reader) == result.frame_count
    assert reader.attrs["recovered"] is True and reader.attrs["complete"] is False
    for key in make_frame(0):
        values = reader.array(key)
        assert values.shape[0] == result.frame_count, key
        for i in range(result.frame_count):
            assert np.all(values[i] == np.asarray(make_frame(i)[key])), (key, i)
    assert not [p for p in final.rglob(".*") if p.is_file()]  # no stray temp or lock files


def test_crashed_writer_without_frames_is_kept_as_corrupt(tmp_path: Path) -> None:
    final = tmp_path / "ep_000004.zarr"
    subprocess.run([sys.executable, str(WRITER_PROC), str(final), "--frames", "0"], check=False, timeout=60)
    partial = partial_path_for(final)
    assert partial.is_dir() and (partial / "zarr.json").is_file()
    result = recover_partial(partial)
    assert result.status == "unrecoverable" and "no committed frames" in result.reason
    assert result.frame_count == 0
    assert result.path == tmp_path / "ep_000004.zarr.corrupt"
    assert (result.path / "zarr.json").is_file()  # data kept
    assert not final.exists() and not partial.exists()


def test_crashed_writer_with_frames_is_recovered(tmp_path: Path) -> None:
    final = tmp_path / "ep.zarr"
    subprocess.run([sys.executable, str(WRITER_PROC), str(final), "--frames", "66"], check=False, timeout=60)
    (results,) = recover_partials(tmp_path)
    assert (results.status, results.frame_count, results.path) == ("recovered", 66, final)
    reader = EpisodeReader(final)
    assert_frame_equal(reader.frame(65), make_frame(65))
    assert zarr.open_array(final / "_packed" / "float64", mode="r").shape[0] == 66  # trimmed to the frames


def test_broken_metadata_is_kept_as_corrupt(tmp_path: Path) -> None:
    empty = tmp_path / "a.zarr.partial"
    empty.mkdir()
    broken = tmp_path / "b.zarr.partial"
    broken.mkdir()
    (broken / "zarr.json").write_text("{not json")
    (tmp_path / "a.zarr.corrupt").mkdir()  # an earlier corrupt copy is not overwritten
    results = {r.partial_path.name: r for r in recover_partials(tmp_path)}
    assert {r.status for r in results.values()} == {"unrecoverable"}
    assert results["a.zarr.partial"].path == tmp_path / "a.zarr.1.corrupt"
    assert results["b.zarr.partial"].path == tmp_path / "b.zarr.corrupt"
    assert (tmp_path / "b.zarr.corrupt" / "zarr.json").read_text() == "{not json"
    assert find_partials(tmp_path) == []


def test_find_partials_searches_recursively(tmp_path: Path) -> None:
    write_episode(tmp_path / "task_a" / "ep_0.zarr", [make_frame(0)])
    for path in (tmp_path / "task_a" / "ep_1.zarr.partial", tmp_path / "task_b" / "day" / "ep_0.zarr.partial"):
        path.mkdir(parents=True)
    assert find_partials(tmp_path) == [
        tmp_path / "task_a" / "ep_1.zarr.partial",
        tmp_path / "task_b" / "day" / "ep_0.zarr.partial",
    ]


frame_arrays = st.tuples(
    hnp.array_shapes(min_dims=0, max_dims=3, min_side=1, max_side=5),
    st.sampled_from([np.uint8, np.uint16, np.int32, np.float32, np.float64, np.bool_]),
)


@settings(max_examples=15, deadline=None)
@given(
    specs=st.dictionaries(st.sampled_from(["a", "b/c", "b/d", "e/f/g"]), frame_arrays, min_size=1),
    n=st.integers(1, 70),
    seed=st.integers(0, 2**16),
)
def test_any_shapes_and_dtypes_round_trip(specs: dict, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    frames = [{key: (rng.random(shape) * 200).astype(dtype) for key, (shape, dtype) in specs.items()} for _ in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        reader = EpisodeReader(write_episode(Path(tmp) / "ep.zarr", frames))
        assert len(reader) == n
        for key, (shape, dtype) in specs.items():
            values = reader.array(key)
            assert values.dtype == dtype and values.shape == (n, *shape)
            np.testing.assert_array_equal(values, np.stack([f[key] for f in frames]))
        assert_frame_equal(reader.frame(n // 2), frames[n // 2])


def test_atomic_writes_replace_whole_files(tmp_path: Path) -> None:
    target = tmp_path / "config.json"
    atomic_write_json(target, {"lr": 0.1})
    atomic_write_json(target, {"lr": 0.2}, fsync=False)
    assert json.loads(target.read_text()) == {"lr": 0.2}
    atomic_write_text(tmp_path / "a.txt", "héllo")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    with atomic_open(tmp_path / "model.pkl") as f:
        pickle.dump({"w": [1, 2]}, f)
    assert pickle.loads((tmp_path / "model.pkl").read_bytes()) == {"w": [1, 2]}


def test_atomic_write_failure_keeps_old_file_and_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint.pt"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_open(target) as f:
        f.write(b"half of the new")
        raise RuntimeError("disk full")
    with pytest.raises(TypeError):
        atomic_write_json(target, {"x": object()})
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
