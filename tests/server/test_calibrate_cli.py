"""`vmc calibrate cameras` on the simulated station: writes a calibration file that loads, reports how close it
came to the true camera poses, and never replaces a file it did not write without `--force`; on the robot
(`--robot lcm`) it refuses a missing or bad guess file, or a camera the guess lacks, before it connects to the arm
(the calibration itself over LCM is tests/sim/test_calibration_lcm.py's)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from server.settings import Settings
from sim.calibration.calibration_file import load_calibration
from sim.scenario import scenario_for_task
from sim.station import camera_spec
from tests.vmc_in_process import vmc


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """Its own data folder; no database (calibrating opens none), so not run once per database engine."""
    return Settings(data_dir=tmp_path / "data")


def test_calibrate_writes_a_loadable_file_and_refuses_to_overwrite_it(settings: Settings, tmp_path: Path) -> None:
    out = tmp_path / "calibration.yaml"
    ran = vmc(settings, "calibrate", "cameras", "--views", "8", "--camera", "left", "--out", str(out))
    assert ran.returncode == 0, ran.stderr
    summary = json.loads(ran.stdout.strip().splitlines()[-1])
    assert summary["file"] == str(out) and list(summary["cameras"]) == ["left"]
    left = summary["cameras"]["left"]
    assert left["X_WC_error_mm"] <= 2.0 and left["X_WC_error_deg"] <= 0.2
    assert left["views"] == {"train": 6, "heldout": 2, "rejected": 0} and left["residuals"]["heldout_px"] < 1.0

    calibration = load_calibration(out).cameras["left"]
    (truth,) = [camera_spec(c) for c in scenario_for_task("reach_t").cameras if c.name == "left"]
    np.testing.assert_allclose(calibration.X_WC_matrix()[:3, 3], truth.X_WC[:3, 3], atol=2e-3)
    np.testing.assert_array_equal(calibration.K_matrix(), truth.K)

    written = out.read_text()
    again = vmc(settings, "calibrate", "cameras", "--views", "8", "--camera", "left", "--out", str(out))
    assert again.returncode == 2 and "--force" in again.stderr
    assert out.read_text() == written
    forced = vmc(settings, "calibrate", "cameras", "--views", "5", "--camera", "left", "--out", str(out), "--force")
    assert forced.returncode == 0, forced.stderr
    assert load_calibration(out).cameras["left"].views.train == 4


def test_the_file_goes_where_the_settings_say(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("VMC_CALIBRATION_FILE", raising=False)
    ran = vmc(settings, "calibrate", "cameras", "--views", "4", "--camera", "right")
    assert ran.returncode == 0, ran.stderr
    assert list(load_calibration(settings.data_dir / "calibration.yaml").cameras) == ["right"]

    chosen = tmp_path / "rig" / "cameras.yaml"
    monkeypatch.setenv("VMC_CALIBRATION_FILE", str(chosen))
    assert Settings().calibration_file == chosen
    ran = vmc(settings, "calibrate", "cameras", "--views", "4", "--camera", "right")
    assert ran.returncode == 0, ran.stderr
    assert json.loads(ran.stdout)["file"] == str(chosen) and chosen.is_file()


def test_bad_requests_are_refused_before_anything_is_written(settings: Settings, tmp_path: Path) -> None:
    out = tmp_path / "calibration.yaml"
    ran = vmc(settings, "calibrate", "cameras", "--camera", "top", "--out", str(out))
    assert ran.returncode == 2 and "unknown camera top" in ran.stderr and "left, right" in ran.stderr
    ran = vmc(settings, "calibrate", "cameras", "--views", "3", "--out", str(out))
    assert ran.returncode == 2 and "--views" in ran.stderr
    assert not out.exists()


def test_the_robot_is_not_moved_without_a_guess_that_loads_and_has_the_camera(
    settings: Settings, tmp_path: Path
) -> None:
    out = tmp_path / "calibration.yaml"

    def refused(*args: str) -> str:
        """The message of a refused `vmc calibrate cameras --robot lcm ...` that never got as far as the arm."""
        ran = vmc(settings, "calibrate", "cameras", "--lcm-url", "memq://", "--out", str(out), *args)
        assert ran.returncode == 2 and "calibrating" not in ran.stderr, ran.stderr
        return ran.stderr

    assert "--guess: --robot lcm needs" in refused("--robot", "lcm")
    missing = tmp_path / "missing.yaml"
    assert f"--guess: {missing}: cannot read" in refused("--robot", "lcm", "--guess", str(missing))
    K = [[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]]
    camera = {"width": 640, "height": 480, "distortion": [0.0] * 5, "X_WC": np.eye(4).tolist()}
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"cameras": {"front": camera}}))
    assert f"{bad}: cameras.front.K: Field required" in refused("--robot", "lcm", "--guess", str(bad))
    guess = tmp_path / "guess.yaml"
    guess.write_text(yaml.safe_dump({"cameras": {"front": {**camera, "K": K}}}))
    message = refused("--robot", "lcm", "--guess", str(guess), "--camera", "top")
    assert "--camera: unknown camera top; the guess file has front" in message
    assert "--guess: only with --robot lcm" in refused("--guess", str(guess))  # the simulation knows its cameras
    assert "--operator-poses: only with --robot lcm" in refused("--operator-poses")
    assert not out.exists()


def test_realsense_cameras_without_pyrealsense2_stop_before_the_arm_is_touched(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # not installed
    monkeypatch.setenv("VMC_CAMERAS", "realsense")
    guess = tmp_path / "guess.yaml"
    K = [[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]]
    camera = {"width": 640, "height": 480, "K": K, "distortion": [0.0] * 5, "X_WC": np.eye(4).tolist()}
    guess.write_text(yaml.safe_dump({"cameras": {"123": camera}}))
    out = tmp_path / "calibration.yaml"
    ran = vmc(settings, "calibrate", "cameras", "--robot", "lcm", "--lcm-url", "memq://", "--guess", str(guess),
              "--out", str(out))  # fmt: skip
    assert ran.returncode == 1 and "pip install 'visuomotor-correspondence[realsense]'" in ran.stderr, ran.stderr
    assert not out.exists()
