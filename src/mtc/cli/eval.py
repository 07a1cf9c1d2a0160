"""``mtc-eval CHECKPOINT [key=value ...]``: evaluate a checkpoint with the paper's protocol.

The model is rebuilt from the configuration stored in the checkpoint; ``key=value`` overrides apply
on top of it (``proposer.postprocess.nms_iou=0.3``, ``data.root=/elsewhere``), ``+key=value`` adds
an option newer than the checkpoint
(``+proposer.network.proposal_head.eval_cluster_sampling=seed_fps``), and these keys set the
evaluation itself:

    eval.seeds=[0,1,2,3,4]     point-sampling seeds (default: those the run was evaluated with after
                               training, so its table is reproduced; the paper's five otherwise)
    eval.split=val|train       the split to evaluate (default val, = test: SUN RGB-D has no labelled
                               test split); train: the training scenes loaded as val is (no
                               augmentation), e.g. for the train side of Table 2's 2D train/test gap
    eval.output_dir=PATH       where the table goes (default: <run folder>/eval_<time>)
    eval.device=cpu|cuda       default: where mtc-train evaluated the run -- the CPU for a
                               trainer.accelerator=cpu run, else cuda when available
    eval.pictures=N            validation scenes drawn with every 2D head next to the GT (default 4;
                               cascades with 2D stages), in <output_dir>/pictures/
    eval.detections=true|false write the first seed's boxes of every 3D stage and scene, with the
                               ground truth, to <output_dir>/detections.npz (default true; read it
                               with mtc.evaluation.saved_detections.load_detections)

and these the qualitative figures (the paper's Fig. 4), in <output_dir>/figures/:

    viz.num_scenes=N           validation scenes drawn (default: the run's, 4; 0: none), each as <scene>_cascade.png
                               (every stage's prediction in cascade order | GT 2D | GT 3D) and
                               <scene>.ply (points coloured by the final boxes, edges sampled as points)
    viz.ply=true|false         write the PLYs (open3d; default: the run's, true); false: the PNGs only
    viz.score_threshold=S      detections drawn: score >= S; null: each 3D stage's best-F1 score on the
                               validation split (figures/operating_points.json). Default: the run's
                               (null unless its configuration says)

An override of a setting mtc-eval does not use (``trainer.*``, ``callbacks``, ``logger``, ``hydra``,
``recipe``, ``painter_run``, ``seed``, ``paths``, ``eval.variants``, ``eval.train_split``, ...) is
refused: it would change nothing. mtc-eval evaluates in one process on ``eval.device``, with the
run's own ``trainer.deterministic`` / ``trainer.benchmark`` (as Lightning set them for mtc-train).

The seeds, counts, threshold and flags are written as mtc-train's overrides are (Hydra's grammar,
:mod:`mtc.cli.values`: ``null``, ``[0,1]``, ``true``) and refused with the same words; the split,
the device and the folder are taken as written.
"""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path

from ..io import unwritable_folder_problem
from .values import TRAINING_ONLY_SETTINGS, check_flag, parse_value, unused_setting

PAPER_SEEDS = [0, 1, 2, 3, 4]  # the paper's five evaluations (§4.1)
EVAL_KEYS = {"seeds", "split", "output_dir", "device", "pictures", "detections"}
VIZ_KEYS = {"num_scenes", "score_threshold", "ply"}
# Settings of a run that mtc-eval has no use for, and why: an override of one would change nothing
# while the user took the table for its measure (trainer.devices=4 evaluated in one process).
UNUSED_SETTINGS = {
    **TRAINING_ONLY_SETTINGS,
    "trainer": ("evaluates in one process on eval.device, without a Lightning Trainer, in the run's own "
                "deterministic mode"),
    "logger": "writes its report to eval.output_dir and sends nothing to a logger",
    "seed": "trains nothing (the evaluation's point-sampling seeds are eval.seeds)",
    "evaluate": "always evaluates",
    "table": "labels no sweep table (mtc-report does)",
    "task_name": "names no run folder (eval.output_dir is where the report goes)",
    "paths": "reads the checkpoint's resolved paths (data.root=PATH evaluates on the data elsewhere)",
    "eval.variants": "evaluates one configuration (a variant is its overrides: give them on the command line)",
    "eval.train_split": "evaluates one split (eval.split=train evaluates the training scenes)",
}


def parse_arguments(argv: list[str]) -> tuple[Path, dict, list[str]]:
    checkpoint, settings, overrides = None, {}, []
    for argument in argv:
        if argument in ("-h", "--help"):
            print(__doc__)
            raise SystemExit(0)
        key = argument.split("=", 1)[0]
        if "=" not in argument:
            if checkpoint is not None:
                raise SystemExit(f"mtc-eval: error: two checkpoints given ({checkpoint}, {argument})")
            checkpoint = Path(argument)
        elif key in ("checkpoint", "ckpt_path"):
            checkpoint = Path(argument.split("=", 1)[1])
        elif key.startswith("eval.") and key[5:] in EVAL_KEYS:
            settings[key] = argument.split("=", 1)[1]
        elif key.startswith("viz."):
            if key[4:] not in VIZ_KEYS:
                raise SystemExit(f"mtc-eval: error: unknown key {key!r}: the viz keys are "
                                 f"{', '.join('viz.' + k for k in sorted(VIZ_KEYS))}")
            settings[key] = argument.split("=", 1)[1]
        else:
            overrides.append(argument)
    if checkpoint is None:
        raise SystemExit("mtc-eval: error: give a checkpoint: mtc-eval path/to/last.ckpt [key=value ...]")
    return checkpoint, settings, overrides


def _setting(settings: dict, key: str, check, default):
    """``settings[key]`` parsed as mtc-train parses it and passed through ``check``; ``default`` where
    it is not given. ValueError naming the key."""
    return default if key not in settings else check(parse_value(key, settings[key]), key)


def main(argv: list[str] | None = None) -> int:
    from ..data.datamodule import EVALUATION_SPLITS
    from ..data.errors import DataError
    from ..engine.build import ConfigError, build_datamodule, overrides_that_change_nothing
    from ..engine.checkpoint import CheckpointError, load_model
    from ..engine.evaluate import check_count, check_score_threshold, check_seeds, evaluate_model, write_pictures
    from ..engine.figures import cascade_painter, figure_writer_problem, write_cascade_figures
    from ..engine.logging import quiet_library_notices
    from ..engine.machine import apply_run_torch_flags, checked_device, run_evaluation_device
    from ..engine.report import report_model_evaluation
    quiet_library_notices()

    checkpoint, settings, overrides = parse_arguments(sys.argv[1:] if argv is None else argv)
    for override in overrides:
        unused = unused_setting(override, UNUSED_SETTINGS)
        if unused is not None:
            print(f"mtc-eval: error: {override}: mtc-eval {UNUSED_SETTINGS[unused]}, so this changes nothing",
                  file=sys.stderr)
            return 2
    try:
        num_pictures = _setting(settings, "eval.pictures", check_count, 4)
        keep_detections = _setting(settings, "eval.detections", check_flag, True)
    except ValueError as error:
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    split = settings.get("eval.split", "val")
    if split not in EVALUATION_SPLITS:   # before the model is loaded: a typo must not cost a minute
        print(f"mtc-eval: error: eval.split must be one of {', '.join(EVALUATION_SPLITS)}, got {split!r}",
              file=sys.stderr)
        return 2
    try:  # before the model is loaded, as the split
        requested_seeds = _setting(settings, "eval.seeds", check_seeds, None)
    except ValueError as error:
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    try:
        device = checked_device(settings.get("eval.device"))
    except ValueError as error:  # only a given one can fail
        print(f"mtc-eval: error: eval.device={settings['eval.device']}: {error}", file=sys.stderr)
        return 2
    try:
        model, cfg = load_model(checkpoint, overrides)
    except (CheckpointError, ConfigError) as error:
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    if "eval.device" not in settings:
        device = run_evaluation_device(cfg)
    apply_run_torch_flags(cfg)
    ineffective = overrides_that_change_nothing(cfg, overrides)
    if ineffective:  # they would leave the table as it was, and the user thinking it measured them
        for message in ineffective:
            print(f"mtc-eval: error: {message}", file=sys.stderr)
        return 2
    stored_viz = cfg.get("viz") or {}  # the run's own figure settings are the defaults
    try:
        num_figures = _setting(settings, "viz.num_scenes", check_count, stored_viz.get("num_scenes", 4))
        score_threshold = _setting(settings, "viz.score_threshold", check_score_threshold,
                                   stored_viz.get("score_threshold"))
        ply = _setting(settings, "viz.ply", check_flag, stored_viz.get("ply", True))
    except ValueError as error:
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    problem = figure_writer_problem(num_figures, ply)
    if problem:  # before the evaluation: the figures come last
        print(f"mtc-eval: error: {problem}", file=sys.stderr)
        return 2
    # By default the seeds the run was evaluated with after training, so that its table is reproduced.
    seeds = requested_seeds or list(cfg.get("eval", {}).get("seeds") or PAPER_SEEDS)
    default_dir = checkpoint.resolve().parent.parent / f"eval_{datetime.now():%Y-%m-%d_%H-%M-%S}"
    output_dir = Path(settings.get("eval.output_dir") or default_dir)
    problem = unwritable_folder_problem(output_dir)
    if problem is None and (output_dir / "metrics.json").exists():
        # Its tables would be replaced and its figures and pictures of other scenes or weights kept.
        problem = "holds an earlier evaluation (metrics.json); give another folder, or delete this one"
    if problem:  # before the evaluation, not after minutes of it
        print(f"mtc-eval: error: eval.output_dir={output_dir}: {problem}", file=sys.stderr)
        return 2
    try:
        datamodule = build_datamodule(cfg)
    except ConfigError as error:  # a data.* override the data module refuses (data.num_points=-5)
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    try:
        datamodule.prepare_data()
        result = evaluate_model(model, datamodule, seeds=seeds, device=device, split=split,
                                iou_thresholds=cfg.get("eval", {}).get("iou_thresholds"),
                                keep_detections=keep_detections)
    except DataError as error:
        gone = not Path(str(cfg.data.root)).is_dir()   # since the run: the override to use is named
        print(f"mtc-eval: error: {error}{' (data.root=PATH evaluates on the data elsewhere)' if gone else ''}",
              file=sys.stderr)
        return 2
    title = f"{checkpoint} (cascade {cfg.cascade.name}{'' if split == 'val' else f', {split} split'})"
    report_model_evaluation(model, result, output_dir, title=title)
    write_pictures(model, datamodule, output_dir / "pictures", num_pictures, device=device)
    if num_figures:
        # The figures draw validation scenes: another split's operating points are not theirs.
        write_cascade_figures(model, datamodule, output_dir / "figures", num_figures, device=device,
                              score_threshold=score_threshold, painter=cascade_painter(cfg),
                              operating_points=result.operating_points if split == "val" else None, ply=ply)
    print(f"report written to {output_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
