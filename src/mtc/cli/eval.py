"""``mtc-eval CHECKPOINT [key=value ...]``: evaluate a checkpoint with the paper's protocol.

The model is rebuilt from the configuration stored in the checkpoint; ``key=value`` overrides apply
on top of it (``proposer.postprocess.nms_iou=0.3``, ``data.root=/elsewhere``), and these keys set
the evaluation itself:

    eval.seeds=[0,1,2,3,4]     point-sampling seeds (default: the paper's five)
    eval.split=val             the split to evaluate
    eval.output_dir=PATH       where the table goes (default: <run folder>/eval_<time>)
    eval.device=cpu|cuda       default: cuda when available
    eval.pictures=N            validation scenes drawn with every 2D head next to the GT (default 4;
                               cascades with 2D stages), in <output_dir>/pictures/
"""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path

EVAL_KEYS = {"seeds", "split", "output_dir", "device", "pictures"}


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
            settings[key[5:]] = argument.split("=", 1)[1]
        else:
            overrides.append(argument)
    if checkpoint is None:
        raise SystemExit("mtc-eval: error: give a checkpoint: mtc-eval path/to/last.ckpt [key=value ...]")
    return checkpoint, settings, overrides


def main(argv: list[str] | None = None) -> int:
    import torch
    from omegaconf import OmegaConf

    from ..engine.build import ConfigError, build_datamodule
    from ..engine.checkpoint import CheckpointError, load_model
    from ..engine.evaluate import evaluate_model, write_pictures
    from ..engine.report import report_model_evaluation

    checkpoint, settings, overrides = parse_arguments(sys.argv[1:] if argv is None else argv)
    try:
        num_pictures = int(settings.get("pictures", 4))
    except ValueError:
        print(f"mtc-eval: error: eval.pictures must be an integer, got {settings['pictures']!r}", file=sys.stderr)
        return 2
    try:
        model, cfg = load_model(checkpoint, overrides)
    except (CheckpointError, ConfigError) as error:
        print(f"mtc-eval: error: {error}", file=sys.stderr)
        return 2
    seeds = OmegaConf.from_dotlist([f"seeds={settings['seeds']}"]).seeds if "seeds" in settings else [0, 1, 2, 3, 4]
    seeds = [int(s) for s in seeds] if not isinstance(seeds, int) else [seeds]
    device = torch.device(settings.get("device") or ("cuda" if torch.cuda.is_available() else "cpu"))
    default_dir = checkpoint.resolve().parent.parent / f"eval_{datetime.now():%Y-%m-%d_%H-%M-%S}"
    output_dir = Path(settings.get("output_dir") or default_dir)
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()
    result = evaluate_model(model, datamodule, seeds=seeds, device=device, split=settings.get("split", "val"),
                            iou_thresholds=cfg.get("eval", {}).get("iou_thresholds"))
    report_model_evaluation(model, result, output_dir, title=f"{checkpoint} (cascade {cfg.cascade.name})")
    write_pictures(model, datamodule, output_dir / "pictures", num_pictures, device=device)
    print(f"report written to {output_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
