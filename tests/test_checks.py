"""The one rule for counts (mtc.checks) and the places a bool or a numpy integer used to slip past
or be refused by a check of their own."""

import numpy as np
import pytest
import torch

from mtc.checks import is_whole_number, whole_number
from mtc.data.dataset import EvaluationSampler, check_sampling_settings
from mtc.geometry import first_points_in_boxes
from mtc.models.backbones import ResNetBackbone
from mtc.models.refiner_points import sample_roi_points


@pytest.mark.parametrize("value, minimum, expected", [
    (0, 0, True), (3, 1, True), (np.int64(3), 1, True), (np.uint8(2), 2, True),
    (0, 1, False), (-1, 0, False), (True, 0, False), (False, 0, False), (np.bool_(True), 0, False),
    (2.0, 1, False), (np.float32(2), 1, False), ("2", 1, False), (None, 0, False), (torch.tensor(2), 1, False),
])
def test_a_whole_number_is_an_integer_not_a_bool_at_least_the_minimum(value, minimum, expected):
    assert is_whole_number(value, minimum) is expected


def test_whole_number_returns_a_python_int_or_names_the_setting():
    value = whole_number(np.int32(7), "eval.pictures", 0)
    assert value == 7 and type(value) is int
    with pytest.raises(ValueError, match=r"^refiner.points_per_roi must be an integer >= 1, got True$"):
        whole_number(True, "refiner.points_per_roi")


def test_a_bool_count_is_refused_where_isinstance_int_let_it_through():
    points, boxes = torch.zeros(4, 3), torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match="limit must be a positive integer, got True"):
        first_points_in_boxes(points, boxes, True)
    with pytest.raises(ValueError, match="in_channels must be a positive integer, got True"):
        ResNetBackbone(depth=18, in_channels=True, pretrained=None)
    with pytest.raises(ValueError, match="num_samples must be a positive integer, got True"):
        sample_roi_points(points[None], boxes[None], True)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got True"):
        EvaluationSampler(3, batch_size=True)


def test_a_numpy_count_is_taken_where_isinstance_int_refused_it():
    points = torch.tensor([[0.1, 0.0, 0.0], [5.0, 5.0, 5.0], [0.0, 0.2, 0.0]])
    boxes = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    index, count = first_points_in_boxes(points, boxes, np.int64(2))
    assert count.tolist() == [2] and index[0].tolist() == [0, 2]


def test_a_fractional_point_count_or_seed_is_refused_by_name():
    with pytest.raises(ValueError, match=r"^num_points must be an integer >= 1, got 2000.5$"):
        check_sampling_settings(2000.5, 0, 0, 8.0, None)
    with pytest.raises(ValueError, match=r"^sampling_seed must be an integer >= 0, got 1.5$"):
        check_sampling_settings(2000, None, 1.5, 8.0, None)


def test_a_numpy_channel_count_is_written_to_the_painter_cache_as_a_json_number(tmp_path):
    import json

    from mtc.data.painter_cache import PainterCacheWriter

    PainterCacheWriter(tmp_path / "cache", np.int64(3), downsample=np.int32(2))
    meta = json.loads((tmp_path / "cache" / "meta.json").read_text())
    assert (meta["num_channels"], meta["downsample"]) == (3, 2)


def test_the_datamodules_counts_refuse_bools_and_fractions():
    from mtc.data.datamodule import SUNRGBDDataModule

    for kwargs, match in (({"batch_size": True}, "batch_size"), ({"eval_batch_size": 2.5}, "eval_batch_size"),
                          ({"num_workers": 1.5}, "num_workers")):
        with pytest.raises(ValueError, match=rf"^{match} must be an integer >= \d, got"):
            SUNRGBDDataModule("/nonexistent", **kwargs)
    module = SUNRGBDDataModule("/nonexistent")
    with pytest.raises(ValueError, match=r"^sampling_seed must be an integer >= 0, got 1.5$"):
        module.set_sampling_seed(1.5)
