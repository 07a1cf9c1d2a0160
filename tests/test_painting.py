"""Painting points from 2D predictions inside the cascade, and the sample-level fusion dropout."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mtc.models.painting import fusion_dropout_mask, paint_points, sample_pixel_features

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_integer_pixels_read_their_own_cell_and_half_pixels_interpolate():
    feature_map = torch.arange(2 * 3 * 4 * 5, dtype=torch.float64).view(2, 3, 4, 5)
    pixels = torch.tensor([[[0.0, 0.0], [4.0, 3.0], [2.0, 1.0]], [[1.5, 2.0], [3.0, 0.5], [-3.0, 9.0]]],
                          dtype=torch.float64)
    got = sample_pixel_features(feature_map, pixels)
    torch.testing.assert_close(got[0, 0], feature_map[0, :, 0, 0])
    torch.testing.assert_close(got[0, 1], feature_map[0, :, 3, 4])
    torch.testing.assert_close(got[0, 2], feature_map[0, :, 1, 2])
    torch.testing.assert_close(got[1, 0], (feature_map[1, :, 2, 1] + feature_map[1, :, 2, 2]) / 2)
    torch.testing.assert_close(got[1, 1], (feature_map[1, :, 0, 3] + feature_map[1, :, 1, 3]) / 2)
    torch.testing.assert_close(got[1, 2], feature_map[1, :, 3, 0])  # off the image: the nearest border cell


def test_strided_map_equals_sampling_its_bilinear_upsampling():
    generator = torch.Generator().manual_seed(0)
    coarse = torch.randn(1, 6, 5, 7, generator=generator, dtype=torch.float64)
    fine = F.interpolate(coarse, scale_factor=4, mode="bilinear", align_corners=False)
    rows, cols = torch.meshgrid(torch.arange(2, 18), torch.arange(2, 26), indexing="ij")  # away from the border
    pixels = torch.stack([cols.flatten(), rows.flatten()], -1)[None].double()
    got = sample_pixel_features(coarse, pixels, stride=4)
    torch.testing.assert_close(got[0], fine[0, :, rows.flatten(), cols.flatten()].T)


def test_paint_points_replaces_the_painted_channels_and_is_differentiable():
    points = torch.randn(2, 10, 4 + 3)
    pixels = torch.randint(0, 6, (2, 10, 2)).float()
    probabilities = torch.rand(2, 11, 6, 6, requires_grad=True)
    painted = paint_points(points, pixels, probabilities)
    assert painted.shape == (2, 10, 4 + 11)
    torch.testing.assert_close(painted[..., :4], points[..., :4], rtol=0, atol=0)
    b, n = 1, 7
    u, v = pixels[b, n].long().tolist()
    torch.testing.assert_close(painted[b, n, 4:], probabilities[b, :, v, u])
    painted[..., 4:].sum().backward()
    assert probabilities.grad.abs().sum() > 0


@pytest.mark.parametrize("batch_size, rate", [(8, 0.5), (2, 0.5), (4, 0.0), (4, 1.0), (5, 0.4)])
def test_dropout_zeroes_exactly_the_expected_number_of_scenes(batch_size, rate):
    counts = set()
    for seed in range(20):
        fused = fusion_dropout_mask(batch_size, rate, torch.Generator().manual_seed(seed))
        assert fused.dtype == torch.bool and fused.shape == (batch_size,)
        counts.add(int((~fused).sum()))
    assert counts == {round(rate * batch_size)}


def test_dropout_of_an_odd_batch_averages_the_rate_and_varies_the_scenes():
    masks = torch.stack([fusion_dropout_mask(3, 0.5, torch.Generator().manual_seed(s)) for s in range(400)])
    dropped = (~masks).sum(1).float()
    assert set(dropped.tolist()) == {1.0, 2.0}
    assert dropped.mean().item() == pytest.approx(1.5, abs=0.15)
    assert ((~masks).float().mean(0) - 0.5).abs().max() < 0.1  # every scene is dropped about half the time
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        fusion_dropout_mask(4, 1.5)
