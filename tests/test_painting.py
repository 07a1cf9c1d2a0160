"""Painting points from 2D predictions inside the cascade, and the sample-level fusion dropout."""

from __future__ import annotations

import pytest
import torch

from mtc.models.painting import fusion_dropout_mask, paint_points

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_paint_points_reads_integer_pixels_exactly_and_interpolates_half_pixels():
    probabilities = torch.arange(2 * 3 * 4 * 5, dtype=torch.float64).view(2, 3, 4, 5)
    pixels = torch.tensor([[[0.0, 0.0], [4.0, 3.0], [2.0, 1.0]], [[1.5, 2.0], [3.0, 0.5], [-3.0, 9.0]]],
                          dtype=torch.float64)
    points = torch.zeros(2, 3, 4, dtype=torch.float64)
    got = paint_points(points, pixels, probabilities)[..., 4:]
    torch.testing.assert_close(got[0, 0], probabilities[0, :, 0, 0])
    torch.testing.assert_close(got[0, 1], probabilities[0, :, 3, 4])
    torch.testing.assert_close(got[0, 2], probabilities[0, :, 1, 2])
    torch.testing.assert_close(got[1, 0], (probabilities[1, :, 2, 1] + probabilities[1, :, 2, 2]) / 2)
    torch.testing.assert_close(got[1, 1], (probabilities[1, :, 0, 3] + probabilities[1, :, 1, 3]) / 2)
    assert not got[1, 2].any()  # off the image: no paint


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
