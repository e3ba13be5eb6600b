"""RGB-D cameras on the real path: frames as realsense2-lcm-driver publishes them decode to the store's images, the
newest frame of each calibrated camera reaches the LCM station undistorted, and a camera that stops is a fault of the
station (nothing commanded or recorded) until it is re-armed; the simulated cameras render the robot where the
drivers' statuses say it is."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest
from drake import lcmt_image, lcmt_image_array
from pydrake.lcm import DrakeLcm

from sim.calibration.camera_rig import CameraFrameError, Undistorter
from sim.lcm.iiwa_arm import ArmFault
from sim.lcm.image_messages import ImageMessageError, camera_channel, decode_rgbd, encode_rgbd
from sim.lcm.lcm_cameras import CameraFault, LcmCameras
from sim.scenario import scenario_for_task
from sim.simulation import CameraFrame, StationSim
from sim.task_runtime import ObjectConfig
from tests.lcm_rig import PER_CAMERA_FRAME, Rig, calibration_of

W, H = 80, 60


def _frame(seed: int = 0) -> CameraFrame:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=-1).astype(np.uint8)  # smooth: JPEG keeps it closely
    depth = rng.integers(300, 2000, (H, W)).astype(np.uint16)
    depth[0, :5] = 0  # no reading
    return CameraFrame(rgb=rgb, depth_mm=depth, label=None)


def _image(name: str, pixels: np.ndarray, pixel_format: int, channel_type: int, method: int, data: bytes) -> lcmt_image:
    image = lcmt_image()
    image.header.frame_name = name
    image.height, image.width = pixels.shape[:2]
    image.row_stride = pixels.shape[1] * pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)
    image.pixel_format, image.channel_type, image.compression_method = pixel_format, channel_type, method
    image.data, image.size = data, len(data)
    return image


def _array(*images: lcmt_image) -> bytes:
    msg = lcmt_image_array()
    msg.header.utime = 42
    msg.images, msg.num_images = list(images), len(images)
    return msg.encode()


def test_a_frame_as_the_realsense_driver_sends_it_decodes_to_the_stores_images() -> None:
    frame = _frame()
    decoded = decode_rgbd(encode_rgbd(frame.rgb, frame.depth_mm, utime=1_500_000))
    assert decoded.utime == 1_500_000
    np.testing.assert_array_equal(decoded.frame.depth_mm, frame.depth_mm)  # depth is lossless (zlib)
    assert decoded.frame.depth_mm.dtype == np.uint16 and decoded.frame.rgb.dtype == np.uint8
    assert np.abs(decoded.frame.rgb.astype(int) - frame.rgb).mean() < 2.0  # JPEG, in RGB order
    assert decoded.frame.label is None


def test_raw_bgr_colour_and_png_depth_decode_too() -> None:
    frame = _frame(1)
    bgr = np.ascontiguousarray(frame.rgb[..., ::-1])
    _, png = cv2.imencode(".png", frame.depth_mm)
    data = _array(
        _image("color", bgr, lcmt_image.PIXEL_FORMAT_BGR, lcmt_image.CHANNEL_TYPE_UINT8,
               lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED, bgr.tobytes()),
        _image("rect_color_aligned_depth", frame.depth_mm, lcmt_image.PIXEL_FORMAT_DEPTH,
               lcmt_image.CHANNEL_TYPE_UINT16, lcmt_image.COMPRESSION_METHOD_PNG, png.tobytes()),
    )  # fmt: skip
    decoded = decode_rgbd(data).frame
    np.testing.assert_array_equal(decoded.rgb, frame.rgb)
    np.testing.assert_array_equal(decoded.depth_mm, frame.depth_mm)


def test_depth_that_is_not_aligned_to_colour_or_broken_data_is_refused_with_the_reason() -> None:
    frame = _frame()
    depth = zlib.compress(frame.depth_mm.tobytes())
    unaligned = _array(
        _image("color", frame.rgb, lcmt_image.PIXEL_FORMAT_RGB, lcmt_image.CHANNEL_TYPE_UINT8,
               lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED, frame.rgb.tobytes()),
        _image("depth", frame.depth_mm, lcmt_image.PIXEL_FORMAT_DEPTH, lcmt_image.CHANNEL_TYPE_UINT16,
               lcmt_image.COMPRESSION_METHOD_ZLIB, depth),
    )  # fmt: skip
    with pytest.raises(ImageMessageError, match="hardware_depth_registration"):
        decode_rgbd(unaligned)
    with pytest.raises(ImageMessageError, match="not an lcmt_image_array"):
        decode_rgbd(b"\x00" * 7)
    truncated = _array(
        _image("color", frame.rgb, lcmt_image.PIXEL_FORMAT_RGB, lcmt_image.CHANNEL_TYPE_UINT8,
               lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED, frame.rgb.tobytes()[:100]),
        _image("rect_color_aligned_depth", frame.depth_mm, lcmt_image.PIXEL_FORMAT_DEPTH,
               lcmt_image.CHANNEL_TYPE_UINT16, lcmt_image.COMPRESSION_METHOD_ZLIB, depth),
    )  # fmt: skip
    with pytest.raises(ImageMessageError, match="color: 100 bytes"):
        decode_rgbd(truncated)


def test_the_newest_frame_of_each_camera_is_given_and_a_silent_camera_is_a_fault() -> None:
    lcm = DrakeLcm("memq://")
    now = [0.0]
    cameras = LcmCameras(lcm, ["123", "456"], max_age_s=0.5, clock=lambda: now[0])
    with pytest.raises(CameraFault, match=r"no image from camera 123 yet \(channel DRAKE_RGBD_CAMERA_IMAGES_123\)"):
        cameras()
    for serial, seed in (("123", 1), ("456", 2), ("123", 3)):  # camera 123 twice: the newest counts
        frame = _frame(seed)
        lcm.Publish(camera_channel(serial), encode_rgbd(frame.rgb, frame.depth_mm, utime=seed))
    lcm.HandleSubscriptions(0)
    frames = cameras()
    np.testing.assert_array_equal(frames["123"].depth_mm, _frame(3).depth_mm)
    np.testing.assert_array_equal(frames["456"].depth_mm, _frame(2).depth_mm)
    assert cameras()["123"] is frames["123"]  # decoded once
    now[0] = 0.6
    with pytest.raises(CameraFault, match="camera 123 sent no image for 600 ms"):
        cameras()


def test_undistortion_puts_a_point_where_the_pinhole_model_projects_it() -> None:
    scenario = scenario_for_task("reach_t", render=True).with_resolution(160, 120)
    calibration = calibration_of(scenario, distortion=[-0.25, 0.08, 0.0, 0.0, 0.0])
    name = scenario.cameras[0].name
    cam = calibration.cameras[name]
    K, dist = cam.K_matrix(), cam.distortion_vector()
    pinhole = np.array([135.0, 25.0])  # near a corner, where barrel distortion moves a point by pixels
    point_C = (np.linalg.inv(K) @ np.append(pinhole, 1.0))[None]
    distorted, _ = cv2.projectPoints(point_C, np.zeros(3), np.zeros(3), K, dist)
    u, v = np.rint(distorted.reshape(2)).astype(int)
    assert np.linalg.norm(distorted.reshape(2) - pinhole) > 2.0
    rgb = np.zeros((120, 160, 3), np.uint8)
    depth = np.zeros((120, 160), np.uint16)
    rgb[v - 1 : v + 2, u - 1 : u + 2] = 255
    depth[v - 1 : v + 2, u - 1 : u + 2] = 1000
    out = Undistorter(name, cam)(CameraFrame(rgb=rgb, depth_mm=depth, label=None))
    ys, xs = np.nonzero(out.rgb[..., 0] > 128)
    assert np.hypot(xs.mean() - pinhole[0], ys.mean() - pinhole[1]) < 1.0
    assert set(np.unique(out.depth_mm)) <= {0, 1000}  # nearest: no blended depths
    plain = calibration_of(scenario).cameras[name]
    frame = CameraFrame(rgb=rgb, depth_mm=depth, label=None)
    assert Undistorter(name, plain)(frame) is frame
    with pytest.raises(CameraFrameError, match="sends 80x60 images; its calibration is for 160x120"):
        Undistorter(name, plain)(CameraFrame(rgb=rgb[:60, :80], depth_mm=depth[:60, :80], label=None))


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig(scenario_for_task("push_plate", render=True, render_labels=False).with_resolution(W, H))


def test_the_station_sees_through_the_simulated_cameras_what_the_simulation_renders(rig: Rig) -> None:
    station = rig.station()
    obs = station.start()
    for _ in range(3):
        obs = station.step(np.zeros(7), render=True)
    assert station.fault is None
    assert sorted(obs.cameras) == ["left", "right"] and obs.X_WO is None
    reference = StationSim(rig.scenario)  # the same robot pose and plate, rendered directly
    reference.reset(ObjectConfig(0.0, 0.0, 0.0))
    plant = reference.station.plant
    context = plant.GetMyMutableContextFromRoot(reference.context)
    drawn = rig.camera_driver
    assert drawn is not None
    plant.SetPositions(context, reference.station.iiwa, drawn._q)
    half = drawn._width_m / 2.0
    plant.SetPositions(context, reference.station.wsg, np.array([half, half]))
    rendered = reference.observe(render=True).cameras
    for name, frame in obs.cameras.items():
        assert frame.rgb.shape == (H, W, 3) and frame.depth_mm.shape == (H, W)
        np.testing.assert_array_equal(frame.depth_mm, rendered[name].depth_mm)
        assert np.abs(frame.rgb.astype(int) - rendered[name].rgb).mean() < 3.0
        assert (frame.depth_mm > 0).mean() > 0.9  # the table and the plate fill the view
    assert [spec.name for spec in station.cameras] == ["left", "right"]


def test_a_camera_that_stops_faults_the_station_until_it_sends_again_and_is_rearmed(rig: Rig) -> None:
    station = rig.station()
    station.start()
    station.step(np.zeros(7))
    assert station.fault is None
    rig.cameras_on = False
    for _ in range(7):  # 0.7 s without images
        station.step(np.zeros(7), render=False)
    assert station.fault is None  # nobody looked yet
    assert station.observe(render=True).cameras == {}
    assert station.fault is not None and "camera left sent no image" in station.fault
    before = rig.arm_driver._held.copy()
    with pytest.raises(ArmFault, match="camera left"):
        station.advance()  # nothing is commanded while a camera is at fault
    np.testing.assert_array_equal(rig.arm_driver._held, before)
    with pytest.raises(ArmFault, match="camera left"):
        station.rearm()  # still silent
    rig.cameras_on = True
    for _ in range(2 * PER_CAMERA_FRAME):
        rig.next_cycle()
    assert station.fault is not None  # it stays until re-armed
    station.rearm()
    assert station.fault is None
    assert sorted(station.step(np.zeros(7), render=True).cameras) == ["left", "right"]
