"""The viser page on the real station: Chromium, `vmc serve --robot lcm` and `vmc robot sim-driver` as separate
processes over UDP multicast in a private network namespace (`_teleop_lcm_proc.py` drives them). The operator's
presses move the hand as the driver measures it, the episode saved from the page is in the API, a driver whose
status stops is a fault on the page and in /api/v1/health, nothing moves until the page's re-arm, and after it the
arm holds where it was and answers the buttons again."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tests.private_network import run_in_private_network

pytestmark = pytest.mark.slow


def test_the_page_teleoperates_records_and_rearms_the_real_station_over_udp(
    tmp_path: Path, screenshot_dir: Path
) -> None:
    script = Path(__file__).with_name("_teleop_lcm_proc.py")
    ran = run_in_private_network(script, tmp_path, screenshot_dir, timeout=600)
    assert ran.returncode == 0, ran.stderr[-4000:]
    report = json.loads(ran.stdout.strip().splitlines()[-1])
    assert report["page_errors"] == []
    start, moved = report["hand_start"], report["hand_moved"]
    assert moved[0] - start[0] > 0.035 and abs(moved[1] - start[1]) < 0.005  # measured through the driver
    saved = re.search(r"saved episode (\d+) \((\d+) frames, success\)", report["body_after_save"])
    assert saved, report["body_after_save"]
    (episode,) = report["episodes"]
    assert episode["id"] == int(saved[1]) and episode["status"] == "complete"
    assert episode["frame_count"] == int(saved[2]) >= 5
    assert "no status on IIWA_STATUS" in report["fault_status"]  # the silent driver, named on the page
    assert "no status on IIWA_STATUS" in report["health_fault"]  # and in /api/v1/health
    still = report["hand_before_fault"]
    assert report["hand_while_faulted"] == pytest.approx(still, abs=0.002)  # a press while faulted moved nothing
    assert "robot fault" not in report["status_rearmed"]
    assert report["hand_rearmed"] == pytest.approx(still, abs=0.002)  # re-armed, it holds where it is
    assert report["hand_jogged_after_rearm"][0] > still[0] + 0.005  # and is commanded again
    assert report["driver_stopped"]["aborted"] is None  # nothing the driver would have refused, the re-arm included
