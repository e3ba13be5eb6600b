"""The real rig's cameras as the settings choose them (`VMC_CAMERAS`): recording on the LCM station keeps each
camera's images with the calibrated K and X_WC and no ground truth, as a simulated episode keeps them; a camera that
stops faults the teleop session; RealSense frames become the store's millimetres; what cannot work is refused at
start with what to do."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from server.db.engine import Database
from server.robot_station import CameraSetupError, open_lcm_station, real_cameras
from server.settings import Settings
from server.viser_app.recording import TeleopRecorder, load_tasks
from server.viser_app.teleop import TeleopSession
from sim.calibration.calibration_file import write_calibration
from sim.calibration.image_feeds import RealSenseImageFeed
from sim.episode_reader import EpisodeReader
from sim.lcm.lcm_cameras import CameraFault, LcmCameras
from sim.realsense import RealSenseCameras, RealSenseMissingError
from sim.recorder import GROUND_TRUTH
from sim.scenario import Scenario, scenario_for_task
from tests.lcm_rig import PER_CAMERA_FRAME, Rig, calibration_of
from tests.vmc_in_process import vmc

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the robot's path, not SQL

ME = 3


@pytest.fixture
def rigs() -> list[Rig]:
    return []


@pytest.fixture
def session(settings: Settings, db: Database, rigs: list[Rig]) -> Iterator[TeleopSession]:
    def make_robot(scenario: Scenario) -> Any:
        rigs.append(Rig(scenario.with_resolution(80, 60)))
        return rigs[-1].station()

    s = TeleopSession(
        load_tasks(db), "push_plate", recorder=TeleopRecorder(db, settings.data_dir), hold_after_s=60.0,
        make_robot=make_robot,
    )  # fmt: skip
    s.take_control(ME)
    yield s
    s.close()


@SQLITE
def test_an_episode_recorded_on_the_real_station_keeps_each_cameras_images_and_calibration(
    session: TeleopSession, settings: Settings, rigs: list[Rig]
) -> None:
    session.tick()
    assert session.start_recording(ME)
    for _ in range(5):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        session.tick()
    session.save_recording(ME, success=True)
    saved = next(m for m in session.tick().messages if m.startswith("saved episode"))
    (store,) = (settings.data_dir / "episodes").rglob("*.zarr")
    reader = EpisodeReader(store)
    frames = len(reader)
    assert f"({frames} frames, success)" in saved and frames >= 5
    scenario = rigs[-1].scenario
    assert scenario is not None
    calibration = calibration_of(scenario)
    for name, cam in calibration.cameras.items():
        assert reader.array(f"cameras/{name}/rgb").shape == (frames, 60, 80, 3)
        depth = reader.array(f"cameras/{name}/depth_mm")
        assert depth.dtype == np.uint16 and (depth > 0).mean() > 0.9
        np.testing.assert_array_equal(reader.array(f"cameras/{name}/K")[0], cam.K_matrix())
        np.testing.assert_array_equal(reader.array(f"cameras/{name}/X_WC")[-1], cam.X_WC_matrix())
    assert reader.attrs["cameras"] == {"left": {"width": 80, "height": 60}, "right": {"width": 80, "height": 60}}
    recorded = reader.keys()
    assert recorded and not any(key.startswith(GROUND_TRUTH) for key in recorded)


@SQLITE
def test_a_camera_that_stops_faults_the_session_and_nothing_is_recorded_until_rearmed(
    session: TeleopSession, settings: Settings, rigs: list[Rig]
) -> None:
    session.tick()
    assert session.start_recording(ME)
    session.tick()
    rigs[-1].cameras_on = False
    messages = []
    for _ in range(6):
        snapshot = session.tick()
        messages += snapshot.messages
    assert snapshot.fault is not None and "camera left sent no image" in snapshot.fault
    assert sum(m.startswith("robot fault: camera left") for m in messages) == 1  # told once
    held = session.sim.X_WE_cmd.translation().copy()
    session.jog(ME, dp_W=(0.01, 0.0, 0.0))
    session.tick()
    np.testing.assert_array_equal(session.sim.X_WE_cmd.translation(), held)  # not commanded while faulted
    rigs[-1].cameras_on = True
    for _ in range(2 * PER_CAMERA_FRAME):  # the camera sends again
        rigs[-1].next_cycle()
    session.rearm(ME)
    snapshot = session.tick()
    assert snapshot.fault is None and "re-armed" in snapshot.messages
    for _ in range(2):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        session.tick()
    session.save_recording(ME, success=False)
    saved = next(m for m in session.tick().messages if m.startswith("saved episode"))
    (store,) = (settings.data_dir / "episodes").rglob("*.zarr")
    reader = EpisodeReader(store)
    assert f"({len(reader)} frames, failure)" in saved
    assert reader.array("cameras/left/rgb").shape[0] == len(reader)  # every recorded step has its images


@SQLITE
def test_cameras_that_cannot_work_are_refused_with_what_to_do(settings: Settings, tmp_path: Any) -> None:
    with pytest.raises(ValueError, match="VMC_CAMERAS=lcm needs VMC_ROBOT=lcm"):
        Settings(cameras="lcm")
    with pytest.raises(ValueError, match="VMC_CAMERAS=sim draws a simulation"):
        Settings(robot="lcm", cameras="sim")
    assert Settings().resolved_cameras == "sim" and Settings(robot="lcm").resolved_cameras == "lcm"
    real = settings.model_copy(update={"robot": "lcm", "lcm_url": "memq://", "calibration_file": tmp_path / "c.yaml"})
    with pytest.raises(CameraSetupError, match=r"c\.yaml does not exist: run `vmc calibrate cameras`"):
        open_lcm_station(real, scenario_for_task("push_plate", render=False))
    write_calibration(tmp_path / "c.yaml", calibration_of(scenario_for_task("push_plate", render=True)))
    station = open_lcm_station(real, scenario_for_task("push_plate", render=False))
    assert [c.name for c in station.cameras] == ["left", "right"]
    assert isinstance(station._cameras, LcmCameras) and station._cameras.channels["left"] == (
        "DRAKE_RGBD_CAMERA_IMAGES_left"
    )
    none = real.model_copy(update={"cameras": "none"})
    assert real_cameras(none) == (None, [])


def test_realsense_cameras_without_pyrealsense2_name_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # not installed
    with pytest.raises(RealSenseMissingError, match=r"pip install 'visuomotor-correspondence\[realsense\]'"):
        RealSenseCameras(["123"], 640, 480)


class _FakeRealSense:
    """pyrealsense2's calls the source makes, answered as a D415 would: 640x480, depth in 0.1 mm units."""

    stream = SimpleNamespace(color="color", depth="depth")
    format = SimpleNamespace(rgb8="rgb8", z16="z16")
    timestamp_domain = SimpleNamespace(global_time="global_time", system_time="system_time", hardware_clock="hw")

    def __init__(self) -> None:
        self.enabled: list[tuple[Any, ...]] = []
        self.stopped = 0
        self.aligned_to: list[str] = []
        self.ready: list[tuple[float, str]] = []  # frame sets poll_for_frames will give: timestamp (ms), domain
        fake = self

        class Config:
            def enable_device(self, serial: str) -> None:
                fake.enabled.append(("device", serial))

            def enable_stream(self, *args: Any) -> None:
                fake.enabled.append(args)

        class Frame:
            def __init__(self, data: np.ndarray) -> None:
                self.data = data

            def get_data(self) -> np.ndarray:
                return self.data

            def __bool__(self) -> bool:
                return True

        class Pipeline:
            def start(self, config: Config) -> Any:
                intr = SimpleNamespace(fx=615.0, fy=616.0, ppx=320.5, ppy=240.5)
                stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr))
                sensor = SimpleNamespace(get_depth_scale=lambda: 0.0001)
                device = SimpleNamespace(first_depth_sensor=lambda: sensor)
                return SimpleNamespace(get_device=lambda: device, get_stream=lambda _s: stream)

            def wait_for_frames(self, timeout_ms: int) -> str:
                return "frameset"

            def poll_for_frames(self) -> Any:
                if not fake.ready:
                    return None
                at, domain = fake.ready.pop(0)
                return SimpleNamespace(get_timestamp=lambda: at, get_frame_timestamp_domain=lambda: domain)

            def stop(self) -> None:
                fake.stopped += 1

        class Align:
            def __init__(self, to: str) -> None:
                fake.aligned_to.append(to)

            def process(self, frames: str) -> Any:
                rgb = np.full((480, 640, 3), 7, np.uint8)
                depth = np.full((480, 640), 12_345, np.uint16)  # 1234.5 mm
                depth[0, 0] = 0
                return SimpleNamespace(get_color_frame=lambda: Frame(rgb), get_depth_frame=lambda: Frame(depth))

        self.config, self.pipeline, self.align = Config, Pipeline, Align


def test_a_realsense_frame_counts_for_calibration_only_when_taken_after_the_hand_settled() -> None:
    rs = _FakeRealSense()
    cameras = RealSenseCameras(["123"], 640, 480, rs=rs)
    now = [1000.0]
    feed = RealSenseImageFeed({"123": cameras}, clock=lambda: now[0])
    feed.settled()
    assert feed.fresh("123") is None  # nothing ready
    rs.ready = [(999_990.0, "global_time"), (1_000_020.0, "global_time")]  # ms: 10 ms before, 20 ms after
    assert feed.fresh("123") is None  # taken before the hand settled
    rgb = feed.fresh("123")
    assert rgb is not None and rgb.shape == (480, 640, 3)
    rs.ready = [(5.0, "hw")]
    with pytest.raises(CameraFault, match="turn the camera's global time on"):
        feed.fresh("123")  # the device's own clock cannot be compared with the host's
    cameras.close()


def test_realsense_frames_are_colour_aligned_with_depth_in_millimetres_and_the_devices_intrinsics() -> None:
    rs = _FakeRealSense()
    cameras = RealSenseCameras(["123"], 640, 480, fps=30, rs=rs)
    assert ("device", "123") in rs.enabled and ("depth", 640, 480, "z16", 30) in rs.enabled
    assert rs.aligned_to == ["color"]  # depth into the colour camera's pixels
    np.testing.assert_allclose(cameras.intrinsics["123"], np.array([[615.0, 0, 320.5], [0, 616.0, 240.5], [0, 0, 1]]))
    frame = cameras()["123"]
    assert frame.rgb.shape == (480, 640, 3) and frame.depth_mm.dtype == np.uint16
    assert frame.depth_mm[1, 1] == 1234 and frame.depth_mm[0, 0] == 0  # 0.1 mm units -> mm; 0 stays no reading
    cameras.close()
    assert rs.stopped == 1


@SQLITE
def test_vmc_robot_sim_cameras_refuses_a_bad_size(settings: Settings) -> None:
    ran = vmc(settings, "robot", "sim-cameras", "--resolution", "640by480")
    assert ran.returncode == 2 and "--resolution" in ran.stderr and "WIDTHxHEIGHT" in ran.stderr
