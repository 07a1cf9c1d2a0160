"""Where a cascade's gradients come from, and how big its optimiser's steps were (docs/results.md,
"Where the norm comes from").

    python scripts/gradient_diagnostics.py terms CKPT [--batches 3]
    python scripts/gradient_diagnostics.py terms --init OVERRIDE [OVERRIDE ...] [--batches 3]
    python scripts/gradient_diagnostics.py adam CKPT [CKPT ...]

terms: on training batches (the training split with its augmentation, torch seeded with 0), each term
of each stage's loss: its value, its weight in that loss (d loss / d term, by autograd: every stage's
loss is a weighted sum of the terms its compute_loss returns) and the norm of the gradient that the
weighted term puts on each stage's parameters (the figure train/<stage>/grad_norm logs for the whole
loss). A nested term shows with its parts (VoteNet's box = centre + heading + size terms). Mean and
range over the batches. CKPT: a run's checkpoint; --init: the untrained model mtc-train would build
from these overrides (seeded with their ``seed``; a painted cascade needs a trained Painter: give a
checkpoint instead).

adam: per stage, the median over its weights of |m^| / (sqrt(v^) + eps) in the checkpoint's optimiser
state (Adam / AdamW): the size of its last steps in units of the learning rate (1 for a gradient of
constant sign and size, less as the second moments remember larger gradients than the present ones).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from mtc.engine.build import build_datamodule, build_model, compose_run
from mtc.engine.checkpoint import config_from_checkpoint, load_model, model_with_weights, read_checkpoint
from mtc.engine.resolvers import run_root


def term_gradients(model, batch: dict) -> dict[tuple[str, str], dict]:
    """``{(stage, term): {"value", "weight", "norms": {stage: gradient norm}}}`` of one batch, with the
    stage's whole loss as term ``loss`` (weight 1)."""
    model.train()
    outputs = model.run_stages(batch)
    losses = model.compute_losses(outputs)
    parameters = {name: [p for p in stage.parameters() if p.requires_grad] for name, stage in model.stages.items()}
    every_parameter = [p for group in parameters.values() for p in group]
    rows = {}
    for stage_name, terms in losses.items():
        total = terms["loss"]
        candidates = {key: value for key, value in terms.items()
                      if key != "loss" and torch.is_tensor(value) and value.requires_grad}
        weights = torch.autograd.grad(total, list(candidates.values()), retain_graph=True, allow_unused=True)
        weighted = {"loss": (1.0, total)}
        weighted.update({key: (float(weight), value) for (key, value), weight in zip(candidates.items(), weights)
                         if weight is not None})  # None: a logged figure the loss does not depend on
        for key, (weight, value) in weighted.items():
            grads = torch.autograd.grad(weight * value, every_parameter, retain_graph=True, allow_unused=True)
            by_parameter = dict(zip(map(id, every_parameter), grads))
            norms = {}
            for name, group in parameters.items():
                present = [by_parameter[id(p)] for p in group if by_parameter[id(p)] is not None]
                if present:  # as train/<stage>/grad_norm is computed (CascadeModule.on_before_optimizer_step)
                    norms[name] = float(torch.nn.utils.get_total_norm(present))
            rows[(stage_name, key)] = {"value": float(value.detach()), "weight": weight, "norms": norms}
    return rows


def _number(value: float) -> str:
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.3g}"  # 9,244 rather than 9.24e+03


def _spread(values: list[float]) -> str:
    mean = _number(float(np.mean(values)))
    return mean if len(values) == 1 else f"{mean} ({_number(min(values))}-{_number(max(values))})"


def print_terms(batches: list[dict], stages: list[str]) -> None:
    print(f"| stage | term | value | weight | {' | '.join(f'grad norm on {s}' for s in stages)} |")
    print("|---|---|---|---|" + "---|" * len(stages))
    for key in batches[0]:
        rows = [batch[key] for batch in batches if key in batch]
        norms = [" " if not any(s in r["norms"] for r in rows)
                 else _spread([r["norms"].get(s, 0.0) for r in rows]) for s in stages]
        print(f"| {key[0]} | {key[1]} | {_spread([r['value'] for r in rows])} | {rows[0]['weight']:.3g} | "
              f"{' | '.join(norms)} |")


def terms_main(args, parser) -> None:
    if bool(args.checkpoint) == bool(args.init):
        parser.error("terms: give a checkpoint or --init OVERRIDES, one of them")
    if args.checkpoint:
        model, cfg = load_model(args.checkpoint)
    else:
        import pytorch_lightning as pl

        cfg = compose_run(args.init, root_dir=run_root(), output_dir=tempfile.mkdtemp(prefix="gradient_diagnostics_"))
        if OmegaConf.select(cfg, "cascade.painter"):  # painted by a Painter trained first (mtc.engine.pointpainting)
            parser.error(f"--init {' '.join(args.init)}: cascade {cfg.cascade.name} is painted, and its paint "
                         "needs a trained Painter: give a checkpoint of the cascade instead")
        pl.seed_everything(int(cfg.seed), verbose=False)
        model = build_model(cfg)
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()
    datamodule.setup("fit")
    torch.manual_seed(0)
    loader = iter(datamodule.train_dataloader())
    batches = []
    for _ in range(args.batches):
        try:
            batch = next(loader)
        except StopIteration:
            break
        torch.manual_seed(len(batches))  # each batch's sampling inside the stages, whatever came before
        batches.append(term_gradients(model, batch))
    print(f"{args.checkpoint or 'untrained: ' + ' '.join(args.init)}; {len(batches)} training batches of "
          f"{cfg.data.batch_size}; mean (range)")
    print_terms(batches, list(model.stages))


def adam_steps(path: Path) -> dict[str, float]:
    """``{stage: median |m^| / (sqrt(v^) + eps)}`` of the optimiser state in the checkpoint ``path``."""
    checkpoint = read_checkpoint(path)
    states = checkpoint.get("optimizer_states") or []
    if len(states) != 1:
        raise ValueError(f"{path}: holds {len(states)} optimiser states, not one (a checkpoint mtc-train wrote "
                         "during a fit has its optimiser's)")
    state, groups = states[0]["state"], states[0]["param_groups"]
    model = model_with_weights(config_from_checkpoint(checkpoint), checkpoint["state_dict"], str(path))
    optimizer = model.configure_optimizers()
    optimizer = optimizer["optimizer"] if isinstance(optimizer, dict) else optimizer
    names = {id(p): name for name, p in model.named_parameters()}
    order = [(names[id(p)], p) for group in optimizer.param_groups for p in group["params"]]
    stored = [(index, group) for group in groups for index in group["params"]]
    if len(stored) != len(order):
        raise ValueError(f"{path}: its optimiser holds {len(stored)} parameters, the model has {len(order)}")
    steps: dict[str, list[torch.Tensor]] = {}
    for (name, parameter), (index, group) in zip(order, stored):
        if index not in state:
            continue  # a parameter that never had a gradient
        moments = state[index]
        if "exp_avg_sq" not in moments:
            raise ValueError(f"{path}: its optimiser is not Adam's (no exp_avg_sq)")
        if moments["exp_avg"].shape != parameter.shape:
            raise ValueError(f"{path}: optimiser slot {index} is {tuple(moments['exp_avg'].shape)}, "
                             f"its parameter {name} {tuple(parameter.shape)}")
        beta1, beta2 = group["betas"]
        step = float(moments["step"])
        first = moments["exp_avg"].abs() / (1 - beta1 ** step)
        second = (moments["exp_avg_sq"] / (1 - beta2 ** step)).sqrt()
        steps.setdefault(name.split(".")[1], []).append((first / (second + group["eps"])).flatten())
    return {stage: float(torch.cat(values).median()) for stage, values in steps.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    terms = commands.add_parser("terms", help="each loss term's gradient norm on each stage")
    terms.add_argument("checkpoint", nargs="?", type=Path)
    terms.add_argument("--init", nargs="+", metavar="OVERRIDE", help="an untrained model from mtc-train's overrides")
    terms.add_argument("--batches", type=int, default=3)
    adam = commands.add_parser("adam", help="each stage's last AdamW step, in units of the learning rate")
    adam.add_argument("checkpoints", nargs="+", type=Path)
    args = parser.parse_args(argv)
    try:  # a checkpoint, configuration or data the user can fix: one line, not a traceback
        if args.command == "terms":
            terms_main(args, terms)
            return
        for path in args.checkpoints:
            steps = adam_steps(path)
            print(f"{path}: " + ", ".join(f"{stage} {value:.4f}" for stage, value in steps.items()))
    except ValueError as error:  # CheckpointError, ConfigError and DataError are ValueErrors
        sys.exit(f"gradient_diagnostics: error: {error}")


if __name__ == "__main__":
    main()
