import numpy as np
import pytest
import scipy.io

from mtc.geometry import Calibration, CalibrationError, depth_to_pixel, pixel_to_depth

SCENES = ["000001", "000002", "000003", "000004"]


@pytest.mark.parametrize("scene_id", SCENES)
def test_every_depth_point_lands_on_the_pixel_it_was_measured_at(sunrgbd_mini, scene_id):
    import cv2

    points = scipy.io.loadmat(sunrgbd_mini / "depth" / f"{scene_id}.mat")["instance"]
    calib = Calibration.from_file(sunrgbd_mini / "calib" / f"{scene_id}.txt")
    image = cv2.imread(str(sunrgbd_mini / "image" / f"{scene_id}.jpg"))[:, :, ::-1]
    uv, depth = calib.depth_to_pixel(points[:, :3])
    height, width = image.shape[:2]
    assert (depth > 0).all()
    # The MATLAB extraction back-projected integer pixels: projections hit pixel centres.
    assert np.abs(uv - np.rint(uv)).max() < 0.01
    pixels = np.rint(uv).astype(int)
    assert pixels[:, 0].min() >= 0 and pixels[:, 0].max() <= width - 1
    assert pixels[:, 1].min() >= 0 and pixels[:, 1].max() <= height - 1
    # ... and it is *their* pixel: the colour stored with each point is the image's colour there,
    # while a one-pixel shift is clearly worse.
    error = np.abs(image[pixels[:, 1], pixels[:, 0]] / 255.0 - points[:, 3:6]).mean()
    shifted = np.abs(image[np.clip(pixels[:, 1] + 1, 0, height - 1), pixels[:, 0]] / 255.0 - points[:, 3:6]).mean()
    assert error < 1e-4 < shifted
    # One point per pixel, as the sensor measured them.
    assert len(np.unique(pixels[:, 1] * width + pixels[:, 0])) == len(points)


def test_round_trip_depth_pixel_depth(sunrgbd_mini):
    calib = Calibration.from_file(sunrgbd_mini / "calib" / "000002.txt")
    rng = np.random.default_rng(0)
    points = rng.uniform([-2, 1, -1], [2, 6, 2], size=(1000, 3))
    uv, depth = calib.depth_to_pixel(points)
    np.testing.assert_allclose(calib.pixel_to_depth(uv, depth), points, atol=1e-9)


def test_batched_torch_projection_matches_numpy(sunrgbd_mini):
    import torch

    calibs = [Calibration.from_file(sunrgbd_mini / "calib" / f"{s}.txt") for s in SCENES[:2]]
    points = torch.rand(2, 100, 3, dtype=torch.float64) * 2 + torch.tensor([0, 2, 0], dtype=torch.float64)
    Rtilt = torch.tensor(np.stack([c.Rtilt for c in calibs]))
    K = torch.tensor(np.stack([c.K for c in calibs]))
    uv, depth = depth_to_pixel(points, Rtilt, K)
    for b, calib in enumerate(calibs):
        expected_uv, expected_depth = calib.depth_to_pixel(points[b].numpy())
        np.testing.assert_allclose(uv[b].numpy(), expected_uv, atol=1e-9)
        np.testing.assert_allclose(depth[b].numpy(), expected_depth, atol=1e-9)
    back = pixel_to_depth(uv, depth, Rtilt, K)
    torch.testing.assert_close(back, points)


def test_text_round_trip(sunrgbd_mini, tmp_path):
    calib = Calibration.from_file(sunrgbd_mini / "calib" / "000003.txt")
    path = tmp_path / "calib.txt"
    path.write_text(calib.to_text())
    again = Calibration.from_file(path)
    np.testing.assert_allclose(again.Rtilt, calib.Rtilt)
    np.testing.assert_allclose(again.K, calib.K)


@pytest.mark.parametrize("content, message", [
    ("1 0 0 0 1 0 0 0 1\n", "expected 2 lines"),
    ("1 0 0 0 1 0 0 0\n529 0 0 0 529 0 365 265 1\n", "Rtilt line has 8 values"),
    ("1 0 0 0 1 0 0 0 1\n529 0 0 0 529 0 365 265 x\n", "K line is not numeric"),
    ("1 0 0 0 1 0 0 0 nan\n529 0 0 0 529 0 365 265 1\n", "non-finite"),
    ("0 0 0 0 0 0 0 0 0\n529 0 0 0 529 0 365 265 1\n", "singular"),
])
def test_bad_calibration_files_are_named(tmp_path, content, message):
    path = tmp_path / "000007.txt"
    path.write_text(content)
    with pytest.raises(CalibrationError, match=message) as info:
        Calibration.from_file(path)
    assert str(path) in str(info.value)
