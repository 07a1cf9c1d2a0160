"""Folds of the training split (mtc.data.folds) and the DataModule's held-out fold."""

from __future__ import annotations

from pathlib import Path

import pytest

from mtc.data.datamodule import SUNRGBDDataModule
from mtc.data.errors import DataError
from mtc.data.folds import HeldOutFold

SCENES = [f"{n:06d}" for n in (5, 1, 9, 3, 7, 2, 8)]  # split-file order, not sorted


@pytest.mark.parametrize("folds", [2, 3, 7])
def test_folds_partition_the_split_and_each_training_set_is_the_rest(folds):
    held_out = [HeldOutFold(index, folds).held_out(SCENES) for index in range(folds)]
    assert sorted(scene for fold in held_out for scene in fold) == sorted(SCENES)  # disjoint, covering
    assert max(map(len, held_out)) - min(map(len, held_out)) <= 1                  # balanced
    for index, fold in enumerate(held_out):
        training = HeldOutFold(index, folds).training(SCENES)
        assert set(training).isdisjoint(fold) and len(training) + len(fold) == len(SCENES)
        assert training == [scene for scene in SCENES if scene in training]     # split-file order kept


def test_fold_k_is_every_kth_scene_of_the_split_file():
    assert HeldOutFold(1, 3).held_out(SCENES) == ["000001", "000007"]  # positions 1 and 4
    assert HeldOutFold(0, 2).training(SCENES) == ["000001", "000003", "000002"]


@pytest.mark.parametrize("value, match", [
    ({"index": 0, "folds": 1}, "folds must be an integer >= 2"),
    ({"index": 2, "folds": 2}, r"index must be an integer in \[0, 2\)"),
    ({"index": -1, "folds": 2}, "index"),
    ({"index": True, "folds": 2}, "index"),
    ({"index": 0, "folds": 2.0}, "folds"),
    ({"index": 0}, "exactly the keys index and folds"),
    ({"index": 0, "folds": 2, "seed": 1}, "exactly the keys"),
    ([0, 2], "must be null or"),
])
def test_bad_folds_are_named(value, match):
    with pytest.raises(ValueError, match=match) as error:
        SUNRGBDDataModule("/nowhere", held_out_fold=value)
    assert "data.held_out_fold" in str(error.value)


@pytest.fixture()
def split_files(tmp_path) -> Path:
    """A root with split files and empty scene files: which scenes a dataset holds is decided before
    any is read (the dataset only checks that they are there)."""
    root = tmp_path / "sunrgbd_trainval"
    for folder, suffix in (("image", "jpg"), ("depth", "mat"), ("calib", "txt"), ("label", "txt")):
        (root / folder).mkdir(parents=True)
        for scene in [*SCENES, "000004", "000006"]:
            (root / folder / f"{scene}.{suffix}").touch()
    (root / "train_data_idx.txt").write_text("".join(f"{int(s)}\n" for s in SCENES))
    (root / "val_data_idx.txt").write_text("4\n6\n")
    return root


def test_the_datamodule_trains_and_evaluates_the_train_split_without_the_held_out_fold(split_files):
    module = SUNRGBDDataModule(split_files, num_workers=0, held_out_fold={"index": 1, "folds": 3})
    expected = [s for s in SCENES if s not in ("000001", "000007")]
    assert module._dataset("train", train=True).scene_ids == expected
    assert module.evaluation_dataset("train").scene_ids == expected
    assert module.evaluation_dataset("val").scene_ids == ["000004", "000006"]  # val is never cut
    whole = SUNRGBDDataModule(split_files, num_workers=0)
    assert whole.evaluation_dataset("train").scene_ids == SCENES


def test_more_folds_than_training_scenes_names_the_split_file(split_files):
    module = SUNRGBDDataModule(split_files, num_workers=0, held_out_fold={"index": 0, "folds": 8})
    with pytest.raises(DataError, match="too few for 8 folds") as error:
        module.evaluation_dataset("train")
    assert "train_data_idx.txt" in str(error.value)
