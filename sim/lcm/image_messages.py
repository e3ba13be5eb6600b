"""RGB-D frames as RobotLocomotion's realsense2-lcm-driver publishes them: one `lcmt_image_array` per camera on
`DRAKE_RGBD_CAMERA_IMAGES_<serial>`, the colour image as JPEG (`color`) and the depth aligned to it as 16-bit
millimetres (`rect_color_aligned_depth`, zlib with the driver's hardware registration, PNG with its software one).

`decode_rgbd` reads what the driver sends (raw, zlib, PNG or JPEG images); `encode_rgbd` writes what it sends, for
the simulated driver. A depth image that is not aligned to the colour one (the driver run without registration) is
refused: the store keeps depth in the colour camera's pixels.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from drake import lcmt_image, lcmt_image_array

from sim.simulation import CameraFrame

CHANNEL_PREFIX = "DRAKE_RGBD_CAMERA_IMAGES_"
COLOR_FRAMES = ("color", "rect_color")
ALIGNED_DEPTH_FRAME = "rect_color_aligned_depth"
UNALIGNED_DEPTH_FRAME = "depth"


class ImageMessageError(ValueError):
    """An image array the app cannot use; the message says which image and why."""


@dataclass(frozen=True)
class RgbdMessage:
    """One camera's decoded frame and the driver's time stamp of it (microseconds)."""

    utime: int
    frame: CameraFrame


def camera_channel(serial: str) -> str:
    """The channel the driver publishes camera `serial`'s images on."""
    return CHANNEL_PREFIX + serial


def encode_rgbd(rgb: np.ndarray, depth_mm: np.ndarray, utime: int, seq: int = 0, jpeg_quality: int = 95) -> bytes:
    """An image array as the driver sends it: JPEG colour, zlib-compressed aligned depth."""
    rgb, depth_mm = np.asarray(rgb, np.uint8), np.asarray(depth_mm, np.uint16)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth_mm.shape != rgb.shape[:2]:
        raise ImageMessageError(f"rgb (H, W, 3) and depth (H, W) of one size, got {rgb.shape} and {depth_mm.shape}")
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ImageMessageError("JPEG encoding failed")
    color = _image(
        "color", utime, seq, rgb.shape, 3, lcmt_image.PIXEL_FORMAT_RGB, lcmt_image.CHANNEL_TYPE_UINT8,
        lcmt_image.COMPRESSION_METHOD_JPEG, jpeg.tobytes(),
    )  # fmt: skip
    depth = _image(
        ALIGNED_DEPTH_FRAME, utime, seq, depth_mm.shape, 2, lcmt_image.PIXEL_FORMAT_DEPTH,
        lcmt_image.CHANNEL_TYPE_UINT16, lcmt_image.COMPRESSION_METHOD_ZLIB,
        zlib.compress(np.ascontiguousarray(depth_mm, "<u2").tobytes(), 1),
    )  # fmt: skip
    msg = lcmt_image_array()
    msg.header.seq, msg.header.utime = seq, utime
    msg.images = [color, depth]
    msg.num_images = 2
    return msg.encode()


def _image(
    frame_name: str,
    utime: int,
    seq: int,
    shape: tuple[int, ...],
    bytes_per_pixel: int,
    pixel_format: int,
    channel_type: int,
    compression: int,
    data: bytes,
) -> lcmt_image:
    image = lcmt_image()
    image.header.seq, image.header.utime, image.header.frame_name = seq, utime, frame_name
    image.height, image.width = shape[0], shape[1]
    image.row_stride = shape[1] * bytes_per_pixel
    image.bigendian = False
    image.pixel_format, image.channel_type, image.compression_method = pixel_format, channel_type, compression
    image.data, image.size = data, len(data)
    return image


def decode_rgbd(data: bytes) -> RgbdMessage:
    """The colour image (RGB uint8) and the aligned depth (mm uint16) of one image array."""
    try:
        msg = lcmt_image_array.decode(data)
    except (ValueError, RuntimeError) as exc:
        raise ImageMessageError(f"not an lcmt_image_array: {exc}") from exc
    images = {image.header.frame_name: image for image in msg.images}
    color = next((images[name] for name in COLOR_FRAMES if name in images), None)
    if color is None:
        raise ImageMessageError(f"no colour image (frames {sorted(images)}; expected one of {list(COLOR_FRAMES)})")
    depth = images.get(ALIGNED_DEPTH_FRAME)
    if depth is None:
        hint = (
            "; the driver sends depth unaligned to colour: run it with --hardware_depth_registration"
            if UNALIGNED_DEPTH_FRAME in images
            else ""
        )
        raise ImageMessageError(f"no {ALIGNED_DEPTH_FRAME} image (frames {sorted(images)}){hint}")
    rgb = _pixels(color, np.uint8, 3)
    if color.pixel_format == lcmt_image.PIXEL_FORMAT_BGR:
        rgb = np.ascontiguousarray(rgb[..., ::-1])
    elif color.pixel_format != lcmt_image.PIXEL_FORMAT_RGB:
        raise ImageMessageError(f"colour image in pixel format {color.pixel_format}, expected RGB or BGR")
    depth_mm = _pixels(depth, np.uint16, 1)
    if depth_mm.shape != rgb.shape[:2]:
        raise ImageMessageError(f"depth {depth_mm.shape} is not the colour image's size {rgb.shape[:2]}")
    return RgbdMessage(utime=int(msg.header.utime), frame=CameraFrame(rgb=rgb, depth_mm=depth_mm, label=None))


def _pixels(image: lcmt_image, dtype: type[np.generic], channels: int) -> np.ndarray:
    """One image's pixels (H, W[, C]) from whichever compression the driver used."""
    name, raw = image.header.frame_name, bytes(image.data)
    method = image.compression_method
    if method in (lcmt_image.COMPRESSION_METHOD_JPEG, lcmt_image.COMPRESSION_METHOD_PNG):
        decoded = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise ImageMessageError(f"{name}: the compressed image does not decode")
        if channels == 3 and decoded.ndim == 3:
            decoded = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)  # OpenCV decodes colour as BGR
        pixels = decoded
    elif method in (lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED, lcmt_image.COMPRESSION_METHOD_ZLIB):
        if method == lcmt_image.COMPRESSION_METHOD_ZLIB:
            try:
                raw = zlib.decompress(raw)
            except zlib.error as exc:
                raise ImageMessageError(f"{name}: zlib data does not decompress ({exc})") from exc
        element = np.dtype(dtype).newbyteorder(">" if image.bigendian else "<")
        row_bytes = image.width * channels * element.itemsize
        if image.row_stride < row_bytes or len(raw) < image.row_stride * image.height:
            raise ImageMessageError(f"{name}: {len(raw)} bytes for {image.height} rows of {image.row_stride}")
        rows = np.frombuffer(raw, np.uint8, image.row_stride * image.height).reshape(image.height, image.row_stride)
        flat = np.ascontiguousarray(rows[:, :row_bytes]).view(element).astype(dtype)
        pixels = flat.reshape(image.height, image.width, channels) if channels > 1 else flat
    else:
        raise ImageMessageError(f"{name}: compression method {method} is not one the driver uses")
    if pixels.dtype != dtype or pixels.shape[:2] != (image.height, image.width):
        raise ImageMessageError(f"{name}: {pixels.dtype} {pixels.shape}, expected {np.dtype(dtype).name}")
    if channels == 3 and (pixels.ndim != 3 or pixels.shape[2] != 3):
        raise ImageMessageError(f"{name}: {pixels.shape}, expected 3 channels")
    return np.ascontiguousarray(pixels)
