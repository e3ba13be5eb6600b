"""An int8 copy of a frozen descriptor network for the control loop, run by ONNX Runtime.

The network's coarse map (`forward_coarse`, BatchNorms folded into the convolutions) is exported to ONNX with a
dynamic batch (torch.onnx's exporter), and quantized statically with ONNX Runtime: weights to int8 per output
channel, activations to uint8 with ranges calibrated on frames the policy was trained on (its own cameras'
demonstration images). The weights keep 7 bits (`reduce_range`): on CPUs without VNNI, ONNX Runtime multiplies
uint8 by int8 with VPMADDUBSW, whose 16-bit sums saturate with full-range weights.

`train_policy` writes the copy beside every policy with a frozen descriptor network; `load_policy(...,
precision="int8")` runs it. The keypoints stay in float32.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig, inference_net, upsample_descriptors
from sim.atomic_io import atomic_write_bytes

CALIBRATION_FRAMES = 32
MAX_BATCH = 64
INPUT = "images"


class _Coarse(torch.nn.Module):
    """`forward_coarse` as a module's forward, for the exporter."""

    def __init__(self, net: DenseDescriptorNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, images: Tensor) -> Tensor:
        return self.net.forward_coarse(images)


# Loggers that report every pass of the export and the quantization at INFO (and triton's absence as a warning).
_CHATTY = ("torch.utils.flop_counter", "torch.onnx", "onnxscript", "onnx_ir", "onnxruntime")


@contextlib.contextmanager
def _quiet(loggers: Sequence[str]) -> Iterator[None]:
    logs = [logging.getLogger(name) for name in loggers]
    levels = [log.level for log in logs]
    for log in logs:
        log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for log, level in zip(logs, levels, strict=True):
            log.setLevel(level)


def calibration_frames(episodes: Sequence[np.ndarray], count: int = CALIBRATION_FRAMES) -> np.ndarray:
    """`count` frames spread evenly over the episodes' (T, H, W, 3) uint8 images, in episode order."""
    index = [(e, t) for e, rgb in enumerate(episodes) for t in range(len(rgb))]
    if not index:
        raise ValueError("no frames to calibrate the int8 descriptor network on")
    picks = np.linspace(0, len(index) - 1, min(count, len(index))).round().astype(int)
    return np.stack([episodes[index[i][0]][index[i][1]] for i in picks])


def write_int8_net(net: DenseDescriptorNet, frames: np.ndarray, path: Path) -> Path:
    """Quantize `net`'s coarse map, calibrated on `frames` ((N, H, W, 3) uint8), into the ONNX file `path`."""
    import onnxruntime.quantization as q
    from onnxruntime.quantization.shape_inference import quant_pre_process

    # A CPU copy whatever device `net` trained on: ONNX Runtime runs the int8 network on the CPU.
    fused = copy.deepcopy(inference_net(net)).to("cpu", memory_format=torch.contiguous_format)
    fused.channels_last = False  # ONNX graphs are NCHW
    images = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    with _quiet(_CHATTY), tempfile.TemporaryDirectory(prefix="vmc-int8-") as tmp:
        exported, prepared, quantized = (Path(tmp) / name for name in ("net.onnx", "pre.onnx", "int8.onnx"))
        example = images[:1].repeat(2, 1, 1, 1)  # a batch of 1 would be taken for a constant
        program = torch.onnx.export(
            _Coarse(fused).eval(),
            (example,),
            input_names=[INPUT],
            dynamic_shapes={"images": {0: batch}},
            dynamo=True,
            verbose=False,
        )
        assert program is not None
        program.save(str(exported))
        quant_pre_process(str(exported), str(prepared))

        class Frames(q.CalibrationDataReader):
            def __init__(self) -> None:
                self._next = iter(images.split(1))

            def get_next(self) -> dict[str, Any] | None:
                image = next(self._next, None)
                return None if image is None else {INPUT: image.numpy()}

        q.quantize_static(
            str(prepared),
            str(quantized),
            Frames(),
            quant_format=q.QuantFormat.QDQ,
            per_channel=True,
            reduce_range=True,
            activation_type=q.QuantType.QUInt8,
            weight_type=q.QuantType.QInt8,
        )
        atomic_write_bytes(path, quantized.read_bytes())
    return path


class Int8DescriptorNet:
    """The int8 ONNX copy with the interface `ml.descriptors.cache.describe` uses: `forward_coarse`, `upsample`,
    and calling it for the image-size descriptor image."""

    def __init__(self, path: Path, config: DescriptorNetConfig, threads: int | None = None) -> None:
        import onnxruntime as ort

        if not path.is_file():
            raise FileNotFoundError(f"no int8 descriptor network at {path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        # Between decisions the loop renders and simulates on the same cores: no busy-waiting threads.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.config = config
        self.path = path

    @property
    def output_stride(self) -> int:
        return self.config.output_stride

    def forward_coarse(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, D, H/s, W/s), as `DenseDescriptorNet.forward_coarse`."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected an image batch (B, 3, H, W), got {tuple(images.shape)}")
        if not 1 <= images.shape[0] <= MAX_BATCH:
            raise ValueError(f"the int8 descriptor network takes 1 to {MAX_BATCH} images, got {images.shape[0]}")
        array = images.detach().float().contiguous().cpu().numpy()
        return torch.from_numpy(self.session.run(None, {INPUT: array})[0])

    def upsample(self, coarse: Tensor, size: tuple[int, int]) -> Tensor:
        return upsample_descriptors(coarse, size, self.config.normalize)

    def __call__(self, images: Tensor) -> Tensor:
        h, w = images.shape[-2:]
        return self.upsample(self.forward_coarse(images), (int(h), int(w)))
