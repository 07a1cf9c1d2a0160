"""What a run prints and writes for people: the config tree, and the evaluation table + JSON."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.syntax import Syntax
from rich.tree import Tree

from ..evaluation import RepeatedResult, metrics_table
from ..io import atomic_write_text

# The groups shown first in the printed config; the rest follow in their own order.
CONFIG_ORDER = ("data", "cascade", "proposer", "recipe", "trainer", "logger", "callbacks", "paths")


def print_config(cfg: DictConfig, console: Console | None = None) -> None:
    """The composed configuration as a rich tree, one branch per group."""
    console = console or Console()
    tree = Tree("config", guide_style="dim")
    keys = [k for k in CONFIG_ORDER if k in cfg] + [k for k in cfg if k not in CONFIG_ORDER]
    for key in keys:
        branch = tree.add(f"[bold]{key}[/bold]")
        value = cfg[key]
        text = OmegaConf.to_yaml(value, resolve=True) if isinstance(value, DictConfig) else str(value)
        branch.add(Syntax(text.rstrip() or "null", "yaml", theme="ansi_dark", background_color="default"))
    console.print(tree)


def write_evaluation_report(result: RepeatedResult, folder: Path, title: str, console: Console | None = None) -> Path:
    """Print the per-class table (mean ± std over the seeds) and write it as markdown + JSON."""
    folder = Path(folder)
    table = metrics_table(result, title=f"{title} — {len(result.seeds)} evaluation(s), seeds {list(result.seeds)}")
    table.print(console)
    table.write_markdown(folder / "table.md")
    table.write_json(folder / "table.json")
    atomic_write_text(folder / "metrics.json", json.dumps(result.to_dict(), indent=2, sort_keys=True))
    return folder
