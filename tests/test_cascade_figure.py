"""The qualitative figures (the paper's Fig. 4): panels in cascade order, boxes where they project, the PLY."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtc.data import batch as keys
from mtc.data.transforms import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB
from mtc.geometry import box_corners, depth_to_pixel, to_box_frame
from mtc.viz.cascade_figure import (DetectionPrediction, SegmentationPrediction, ordinal, scene_figure,
                                    scene_panels)
from mtc.viz.draw import TITLE_BAR_HEIGHT, class_colour
from mtc.viz.ply import OUTSIDE_GREY, box_wireframe_points, write_scene_ply

H, W = 96, 128
K = np.array([[100.0, 0.0, 65.0], [0.0, 100.0, 49.0], [0.0, 0.0, 1.0]])  # MATLAB 1-based principal point
# Upright depth: y forward, z up. A 1 m chair 3 m in front of the camera, turned by 0.3 rad.
CHAIR = np.array([0.2, 3.0, 0.0, 1.0, 0.8, 1.0, 0.3])


def scene_batch(pad: int = 0) -> dict:
    """One scene of a grey image (``pad`` columns of padding on the right), its GT mask and the chair."""
    grey = (np.full((3, 1, 1), 120.0) - np.asarray(IMAGENET_MEAN_RGB)[:, None, None]) / np.asarray(
        IMAGENET_STD_RGB)[:, None, None]
    image = np.zeros((1, 4, H, W + pad), dtype=np.float32)
    image[0, :3, :, :W] = grey
    seg = np.zeros((1, H, W + pad), dtype=np.int64)
    seg[0, 30:60, 40:80] = 4  # chair label 3 -> segmentation label 4
    seg[0, :, W:] = 255
    return {
        keys.IMAGE: torch.from_numpy(image), keys.IMAGE_SIZE: torch.tensor([[H, W]]),
        keys.SEG_GT: torch.from_numpy(seg),
        keys.GT_BOXES: torch.tensor(CHAIR[None, None], dtype=torch.float32),
        keys.GT_LABELS: torch.tensor([[3]]), keys.GT_VALID: torch.tensor([[True]]),
        keys.CALIB_RTILT: torch.eye(3)[None], keys.CALIB_K: torch.tensor(K[None], dtype=torch.float32),
        keys.SCENE_ID: ["000001"],
    }


def detection(stage: str, score: float, label: int = 3) -> DetectionPrediction:
    return DetectionPrediction(stage, CHAIR[None].copy(), np.array([label]), np.array([score]))


def segmentation(stage: str, label: int, width: int = W) -> SegmentationPrediction:
    return SegmentationPrediction(stage, np.full((H, width), label, dtype=np.int64), "dl3+aux")


def test_ordinals():
    assert [ordinal(n) for n in (1, 2, 3, 4, 11, 12, 13, 21, 22, 101)] == [
        "1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd", "101st"]


@pytest.mark.parametrize("order, expected", [
    (["2d:painter", "3d:proposer", "2d:seg3dto2d", "3d:refiner"],
     ["1st 2D pred. (painter", "1st 3D pred. (proposer", "2nd 2D pred. (seg3dto2d", "2nd 3D pred. (refiner"]),
    (["3d:proposer", "3d:refiner"], ["1st 3D pred. (proposer", "2nd 3D pred. (refiner"]),
    (["3d:proposer"], ["1st 3D pred. (proposer"]),
])
def test_panels_follow_the_cascade_then_the_ground_truth(order, expected):
    predictions = [segmentation(name, 2) if kind == "2d" else detection(name, 0.9)
                   for kind, name in (entry.split(":") for entry in order)]
    panels = scene_panels(scene_batch(), 0, predictions)
    titles = [title for title, _ in panels]
    assert len(titles) == len(order) + 3
    assert [t.split(",")[0] for t in titles[:len(order)]] == expected
    assert titles[len(order)].startswith("GT 2D") and titles[len(order) + 1] == "GT 3D (1 boxes)"
    assert titles[-1] == "legend"
    for (title, panel), prediction in zip(panels, predictions):
        assert panel.shape == (H, W, 3)
        if isinstance(prediction, SegmentationPrediction):  # the label's palette colour everywhere
            assert (panel == class_colour(1)).all()
    figure = scene_figure(scene_batch(), 0, predictions)
    assert figure.shape[0] == H + TITLE_BAR_HEIGHT
    assert figure.shape[1] == sum(panel.shape[1] for _, panel in panels) + 4 * (len(panels) - 1)


def projected_box_bounds(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pixels, _ = depth_to_pixel(box_corners(box[None])[0], np.eye(3), K)
    return pixels.min(0), pixels.max(0)


def test_boxes_above_the_threshold_change_the_pixels_where_they_project():
    batch = scene_batch(pad=16)  # the padding is cropped away: panels are the scene's W wide
    panels = scene_panels(batch, 0, [detection("proposer", 0.8), detection("refiner", 0.3)], score_threshold=0.5)
    (_, shown), (_, hidden), (gt_title, gt) = panels[0], panels[1], panels[3]
    background = np.array([120, 120, 120], dtype=np.uint8)
    assert (hidden == background).all()  # 0.3 < 0.5: nothing drawn
    changed = (shown != background).any(-1)
    assert shown.shape == (H, W, 3) and changed.sum() > 50
    low, high = projected_box_bounds(CHAIR)
    rows, cols = np.nonzero(changed)
    # The wireframe lies within the projected corners (2 px of line width; the score text above them).
    assert cols.min() >= low[0] - 3 and cols.max() <= high[0] + 3
    assert rows.max() <= high[1] + 3 and rows.min() >= low[1] - 20
    assert changed.mean() < 0.25  # a wireframe, not a filled box
    assert (shown[changed] == class_colour(3)).all(-1).any()  # in the chair's colour
    # GT 3D draws the GT chair at the same place (without a score).
    assert gt_title.startswith("GT 3D")
    gt_changed = (gt != background).any(-1)
    assert gt_changed.sum() > 50 and not (gt_changed & ~changed).any()
    gt_rows, gt_cols = np.nonzero(gt_changed)
    assert gt_rows.min() >= low[1] - 3 and gt_rows.max() <= high[1] + 3
    # Each projected corner is on the wireframe.
    for u, v in depth_to_pixel(box_corners(CHAIR[None])[0], np.eye(3), K)[0]:
        assert gt_changed[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].any()


def test_each_stage_is_drawn_from_its_own_threshold():
    background = np.array([120, 120, 120], dtype=np.uint8)
    predictions = [detection("proposer", 0.3), detection("refiner", 0.3)]
    panels = scene_panels(scene_batch(), 0, predictions, score_threshold={"proposer": 0.5, "refiner": 0.25})
    (proposer_title, proposer), (refiner_title, refiner) = panels[:2]
    assert proposer_title == "1st 3D pred. (proposer, 0 boxes >= 0.5)" and (proposer == background).all()
    assert refiner_title == "2nd 3D pred. (refiner, 1 boxes >= 0.25)" and (refiner != background).any(-1).sum() > 50
    with pytest.raises(ValueError, match="no score threshold for the 3D stage 'refiner'"):
        scene_panels(scene_batch(), 0, predictions, score_threshold={"proposer": 0.5})


def test_a_prediction_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="smaller than the scene's image"):
        scene_panels(scene_batch(), 0, [segmentation("painter", 1, width=W - 1)])
    with pytest.raises(ValueError, match="labels outside"):
        scene_panels(scene_batch(), 0, [segmentation("painter", 11)])
    batch = scene_batch()
    del batch[keys.CALIB_K]
    with pytest.raises(ValueError, match="calib_K"):
        scene_panels(batch, 0, [])


def test_ply_round_trips_through_open3d_with_the_class_colours(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([-1, 2, -0.8], [1.5, 4.5, 1.0], (2000, 3)), np.ones((2000, 1))], 1)
    chair, table = CHAIR, np.array([0.5, 3.2, 0.1, 1.0, 1.0, 0.6, 0.0])  # overlapping boxes
    boxes, labels, scores = np.stack([chair, table]), np.array([3, 1]), np.array([0.9, 0.6])
    path = write_scene_ply(tmp_path / "scene.ply", points, boxes, labels, scores, edge_step=0.05)
    cloud = o3d.io.read_point_cloud(str(path))
    xyz, colours = np.asarray(cloud.points), np.rint(np.asarray(cloud.colors) * 255).astype(np.int64)
    edges, owner = box_wireframe_points(boxes, 0.05)
    assert len(xyz) == len(points) + len(edges)
    np.testing.assert_allclose(xyz[:len(points)], points[:, :3], rtol=0, atol=1e-12)

    in_chair = np.all(np.abs(to_box_frame(points[:, :3], chair)) <= chair[3:6] / 2, -1)
    in_table = np.all(np.abs(to_box_frame(points[:, :3], table)) <= table[3:6] / 2, -1)
    assert in_chair.sum() > 5 and in_table.sum() > 5 and (in_chair & in_table).any()
    scene = colours[:len(points)]
    assert (scene[in_chair] == class_colour(3)).all()  # the chair scores higher where the two overlap
    assert (scene[in_table & ~in_chair] == class_colour(1)).all()
    assert (scene[~in_chair & ~in_table] == OUTSIDE_GREY).all()

    # The wireframes: on the boxes' edges (two of the three box-frame coordinates on a face), box colours.
    np.testing.assert_allclose(xyz[len(points):], edges, atol=1e-12)
    for index, box in enumerate(boxes):
        local = to_box_frame(edges[owner == index], box)
        on_face = np.isclose(np.abs(local), box[3:6] / 2, atol=1e-9).sum(-1)
        assert (on_face >= 2).all()
        assert (colours[len(points):][owner == index] == class_colour(int(labels[index]))).all()
    assert len(edges) >= 12 * 2 * len(boxes) and np.diff(owner).min() >= 0


def test_ply_without_boxes_is_the_grey_cloud_and_bad_input_is_refused(tmp_path):
    import open3d as o3d

    points = np.random.default_rng(1).normal(size=(50, 3))
    cloud = o3d.io.read_point_cloud(str(write_scene_ply(tmp_path / "empty.ply", points, np.zeros((0, 7)),
                                                        np.zeros(0, dtype=int))))
    assert len(cloud.points) == 50 and (np.rint(np.asarray(cloud.colors) * 255) == OUTSIDE_GREY).all()
    with pytest.raises(ValueError, match="one of each per box"):
        write_scene_ply(tmp_path / "bad.ply", points, CHAIR[None], np.array([1, 2]))
    with pytest.raises(ValueError, match="edge_step"):
        box_wireframe_points(CHAIR[None], 0.0)
    assert not (tmp_path / "bad.ply").exists()


# -- on a real (untrained, tiny) cascade: what mtc-eval viz.num_scenes=N writes ------------------------
@pytest.fixture(scope="module")
def tiny_cascade(tmp_path_factory):
    """An untrained 3d2d3d cascade on the tiny synthetic data of tests/test_train_eval.py, saved as an mtc
    checkpoint (the state dict and the configuration, what mtc-eval reads), and a Painter stage."""
    from test_train_eval import TINY_2D, compose_train

    from mtc.engine.build import build_datamodule, build_model, build_stage

    tmp_path = tmp_path_factory.mktemp("figures")
    cfg = compose_train(tmp_path, TINY_2D + ["cascade=3d2d3d"])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()
    checkpoint = tmp_path / "last.ckpt"
    torch.save({"state_dict": model.state_dict(), "mtc_config": model.mtc_config}, checkpoint)
    return tmp_path, cfg, model, datamodule, build_stage(cfg, "painter").eval(), checkpoint


def test_write_cascade_figures_draws_every_stage_of_the_cascade(tiny_cascade):
    import cv2
    import open3d as o3d

    from mtc.engine.figures import stage_predictions, write_cascade_figures
    from mtc.engine.evaluate import move_batch

    tmp_path, cfg, model, datamodule, painter, _ = tiny_cascade
    datamodule.setup("validate")
    batch = next(iter(datamodule.val_dataloader()))
    with torch.no_grad():
        predictions = stage_predictions(model, model(move_batch(batch, torch.device("cpu"))), painter)
    assert [(type(p).__name__, p.stage) for p in predictions[0]] == [
        ("SegmentationPrediction", "painter"), ("DetectionPrediction", "proposer"),
        ("SegmentationPrediction", "seg3dto2d"), ("DetectionPrediction", "refiner")]
    height, width = batch[keys.IMAGE_SIZE][0].tolist()
    assert predictions[0][0].labels.shape == (height, width)

    written = write_cascade_figures(model, datamodule, tmp_path / "figures", num_scenes=5, device="cpu",
                                    score_threshold=0.0, painter=painter)
    assert len(written) == 2 * cfg.data.synthesize.val  # 5 asked, the split has 2 scenes: PNG + PLY each
    assert [p.suffix for p in written] == [".png", ".ply"] * cfg.data.synthesize.val
    figure = cv2.imread(str(written[0]))
    assert figure.shape[0] == TITLE_BAR_HEIGHT + height
    assert figure.shape[1] > 6 * width  # 4 predictions + GT 2D + GT 3D + legend
    cloud = o3d.io.read_point_cloud(str(written[1]))
    assert len(cloud.points) >= cfg.data.num_points
    with pytest.raises(ValueError, match="score_threshold"):
        write_cascade_figures(model, datamodule, tmp_path / "x", 1, "cpu", score_threshold=1.5)
    assert not (tmp_path / "figures" / "operating_points.json").exists()  # a fixed threshold needs none
    grad_enabled = []  # the figures' forward passes record no autograd graph
    hook = model.register_forward_pre_hook(lambda *_: grad_enabled.append(torch.is_grad_enabled()))
    png_only = write_cascade_figures(model, datamodule, tmp_path / "png_only", num_scenes=1, device="cpu",
                                     score_threshold=0.0, painter=painter, ply=False)
    hook.remove()
    assert [p.suffix for p in png_only] == [".png"] and not list((tmp_path / "png_only").glob("*.ply"))
    assert grad_enabled and not any(grad_enabled)


def test_by_default_each_stage_is_drawn_from_its_best_f1_score(tiny_cascade):
    import json

    from mtc.engine.figures import stage_operating_points, write_cascade_figures

    tmp_path, _, model, datamodule, _, _ = tiny_cascade
    folder = tmp_path / "figures_best_f1"
    written = write_cascade_figures(model, datamodule, folder, num_scenes=1, device="cpu")
    assert [p.suffix for p in written] == [".png", ".ply"]
    stored = json.loads((folder / "operating_points.json").read_text())
    assert list(stored) == ["proposer", "refiner"]
    points = stage_operating_points(model, datamodule, "cpu")
    for name, point in points.items():  # an untrained cascade may have no true positive: then no score
        assert stored[name] == (point.to_dict() if point else {"score": None, "iou_threshold": 0.25})
        if point:
            assert 0.0 <= point.score <= 1.0 and 0.0 < point.f1 <= 1.0
    # The evaluation's first pass finds the same points (what training and mtc-eval hand the figures),
    # without changing what it measures.
    from mtc.engine.evaluate import evaluate_model

    result = evaluate_model(model, datamodule, seeds=[0], device=torch.device("cpu"))
    assert result.operating_points == points
    from mtc.engine.evaluate import evaluate_once

    assert evaluate_once(model, datamodule, 0, torch.device("cpu")) == pytest.approx(result.runs[0], nan_ok=True, rel=0, abs=0)
    given = {"proposer": points["proposer"], "refiner": None}
    write_cascade_figures(model, datamodule, folder, num_scenes=1, device="cpu", operating_points=given)
    assert json.loads((folder / "operating_points.json").read_text())["refiner"] == {"score": None,
                                                                                     "iou_threshold": 0.25}


def test_the_figures_draw_each_stage_from_its_operating_points_score(tiny_cascade, monkeypatch):
    """The untrained cascade has no operating point of its own (no true positive), so points are
    handed in: the proposer's boxes are drawn from its point's score, the refiner's from the default."""
    import json

    import mtc.engine.figures as figures
    from mtc.evaluation.operating_point import OperatingPoint

    tmp_path, _, model, datamodule, _, _ = tiny_cascade
    drawn = []
    scene_figure = figures.scene_figure
    monkeypatch.setattr(figures, "scene_figure", lambda outputs, index, scene, thresholds: drawn.append(thresholds)
                        or scene_figure(outputs, index, scene, thresholds))
    point = OperatingPoint(score=0.37, precision=0.5, recall=0.25, f1=1 / 3, detections=8, iou_threshold=0.25)
    folder = tmp_path / "figures_given_points"
    figures.write_cascade_figures(model, datamodule, folder, num_scenes=1, device="cpu", ply=False,
                                  operating_points={"proposer": point, "refiner": None})
    assert drawn == [{"proposer": 0.37, "refiner": figures.DEFAULT_SCORE_THRESHOLD}]
    assert json.loads((folder / "operating_points.json").read_text())["proposer"]["score"] == 0.37


def test_mtc_eval_writes_the_figures_and_refuses_bad_viz_keys(tiny_cascade, capsys, request):
    from mtc.cli.eval import main

    tmp_path, _, _, _, _, checkpoint = tiny_cascade
    out = tmp_path / "eval"
    common = [str(checkpoint), "eval.seeds=[0]", f"eval.output_dir={out}", "eval.device=cpu", "eval.pictures=0"]
    assert main(common + ["viz.num_scenes=1", "viz.score_threshold=0.2"]) == 0
    assert len(list((out / "figures").glob("*_cascade.png"))) == 1
    assert len(list((out / "figures").glob("*.ply"))) == 1
    capsys.readouterr()
    assert main(common + ["viz.num_scenes=-1"]) == 2
    assert "viz.num_scenes must be an integer >= 0" in capsys.readouterr().err
    assert main(common + ["viz.num_scenes=1", "viz.score_threshold=null", f"eval.output_dir={out}_best_f1"]) == 0
    assert (tmp_path / "eval_best_f1" / "figures" / "operating_points.json").is_file()
    assert main(common + ["viz.score_threshold=high"]) == 2
    assert "viz.score_threshold must be a number in [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="viz.num_scenes, viz.ply, viz.score_threshold"):
        main(common + ["viz.scenes=2"])
    # viz.ply=false: the PNGs only; where open3d does not import, viz.ply=true is refused before the evaluation.
    assert main(common + ["viz.num_scenes=1", "viz.ply=false", f"eval.output_dir={out}_png"]) == 0
    assert [p.suffix for p in (tmp_path / "eval_png" / "figures").glob("*_cascade.*")] == [".png"]
    assert not list((tmp_path / "eval_png" / "figures").glob("*.ply"))
    assert main(common + ["viz.ply=maybe"]) == 2
    assert "viz.ply must be true or false, got 'maybe'" in capsys.readouterr().err
    request.getfixturevalue("without_open3d")
    assert main(common + ["viz.num_scenes=1", f"eval.output_dir={out}_no_open3d"]) == 2
    err = capsys.readouterr().err
    assert "open3d, which does not import here (ImportError: open3d is not installed here)" in err
    assert "viz.ply=false" in err
    assert not (tmp_path / "eval_no_open3d").exists()  # refused before anything was written
    assert main(common + ["viz.num_scenes=1", "viz.ply=false", f"eval.output_dir={out}_no_open3d"]) == 0


def test_cascade_painter_loads_the_painter_of_a_painted_cascade(tiny_cascade, caplog):
    from test_train_eval import TINY_2D, compose_train

    from mtc.engine.build import build_model
    from mtc.engine.figures import cascade_painter
    from mtc.models.painter import Painter

    tmp_path, cfg, _, _, _, cascade_checkpoint = tiny_cascade
    assert cascade_painter(cfg) is None  # 3d2d3d is not painted
    painter_model = build_model(compose_train(tmp_path, TINY_2D + ["cascade=2d"]))
    checkpoint = tmp_path / "painter.ckpt"
    torch.save({"state_dict": painter_model.state_dict(), "mtc_config": painter_model.mtc_config}, checkpoint)
    painted = {"cascade": {"name": "2d3d2d3d", "painter": True}, "painter": {"ckpt": str(checkpoint)}}
    painter = cascade_painter(painted)
    assert isinstance(painter, Painter)
    for key, value in painter_model.stages["painter"].state_dict().items():
        torch.testing.assert_close(painter.state_dict()[key], value, rtol=0, atol=0)
    for missing in (tmp_path / "gone.ckpt", cascade_checkpoint):  # no file; a checkpoint without a Painter
        with caplog.at_level("WARNING"):
            assert cascade_painter({**painted, "painter": {"ckpt": str(missing)}}) is None
        assert missing.name in caplog.text


def test_a_threshold_is_never_printed_above_itself():
    from mtc.viz.cascade_figure import threshold_text

    assert [threshold_text(t) for t in (0.5, 0.25, 0.1622755, 0.2478254, 0.996, 0.9999996, 0.0, 1.0)] == [
        "0.5", "0.25", "0.16", "0.2478", "0.996", "0.9999996", "0", "1"]
