"""Heatmaps and best matches over descriptor images, and the pictures made of them."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from ml.descriptors.heatmaps import best_match, descriptor_at, descriptor_image_rgb, heatmap, heatmap_overlay_png

D, H, W = 4, 12, 16


@pytest.fixture
def planted() -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
    """A source descriptor (from pixel (5, 3) of a source image) planted at pixel (11, 7) of a target image."""
    gen = torch.Generator().manual_seed(0)
    source = torch.rand(D, H, W, generator=gen)
    target = torch.rand(D, H, W, generator=gen) + 2.0  # far from every source descriptor ...
    d = descriptor_at(source, (5, 3))
    target[:, 7, 11] = d  # ... except here
    return target, d, (11, 7)


def test_descriptor_at_reads_column_u_row_v() -> None:
    des = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    assert torch.equal(descriptor_at(des, (3, 1)), des[:, 1, 3])
    assert torch.equal(descriptor_at(des, torch.tensor([3, 1])), des[:, 1, 3])
    with pytest.raises(IndexError):
        descriptor_at(des, (4, 0))


def test_best_match_finds_the_planted_descriptor(planted: tuple[torch.Tensor, torch.Tensor, tuple[int, int]]) -> None:
    target, d, uv = planted
    match = best_match(target, d)
    assert match.uv == uv
    assert match.distance == pytest.approx(0.0, abs=1e-6)


def test_heatmap_peaks_at_one_on_the_match(planted: tuple[torch.Tensor, torch.Tensor, tuple[int, int]]) -> None:
    target, d, (u, v) = planted
    heat = heatmap(target, d, sigma=0.5)
    assert heat.shape == (H, W)
    assert float(heat[v, u]) == pytest.approx(1.0)
    flat = int(torch.argmax(heat))
    assert divmod(flat, W) == (v, u)
    assert float(heat.min()) >= 0.0 and float(heat.max()) == pytest.approx(1.0)
    assert torch.allclose(heat, torch.exp(-((target - d[:, None, None]) ** 2).sum(0) / 0.25))


def test_overlay_is_a_png_of_the_image_size(planted: tuple[torch.Tensor, torch.Tensor, tuple[int, int]]) -> None:
    target, d, uv = planted
    rgb = np.full((H, W, 3), 128, dtype=np.uint8)
    png = heatmap_overlay_png(rgb, heatmap(target, d, 0.5), uv)
    picture = Image.open(io.BytesIO(png))
    assert picture.format == "PNG" and picture.size == (W, H) and picture.mode == "RGB"
    assert np.asarray(picture).shape == (H, W, 3)
    with pytest.raises(ValueError, match="differ in size"):
        heatmap_overlay_png(rgb, np.zeros((H, W + 1)), uv)


def test_overlay_without_matplotlib(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` raise ImportError
    heat = np.linspace(0, 1, 20 * 30).reshape(20, 30)
    png = heatmap_overlay_png(np.zeros((20, 30, 3), dtype=np.uint8), heat, None, alpha=1.0)
    colours = np.asarray(Image.open(io.BytesIO(png)))
    assert colours.shape == (20, 30, 3)
    assert colours[0, 0, 2] > colours[0, 0, 0]  # cold end blue
    assert colours[-1, -1, 0] > colours[-1, -1, 2]  # hot end red


@pytest.mark.parametrize("dim", [1, 3, 8])
def test_descriptor_image_rgb_spans_the_colour_range(dim: int) -> None:
    des = torch.randn(dim, H, W, generator=torch.Generator().manual_seed(dim))
    rgb = descriptor_image_rgb(des)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert rgb[..., 0].min() == 0 and rgb[..., 0].max() == 255
    if dim == 3:  # the channels themselves, each stretched
        ranked = np.argsort(des[1].flatten().numpy(), kind="stable")
        assert (np.diff(rgb[..., 1].flatten()[ranked].astype(int)) >= 0).all()
