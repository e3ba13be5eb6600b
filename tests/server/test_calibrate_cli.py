"""`vmc calibrate cameras` on the simulated station: writes a calibration file that loads, reports how close it
came to the true camera poses, and never replaces a file it did not write without `--force`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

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
