"""What a run ran on, recorded in its status.json and printed by the benchmarks.

A timing means little without the machine: the development machines are "2-core AMD EPYC" VMs whose
CPU changes from one boot to the next (2026-12-22's, family 23 model 1 -- Zen 1 at 2.0 GHz -- ran the
cascade's training step 2.6x slower than 2026-12-13's, docs/benchmarks.md), and
``platform.processor()`` is empty on Linux. So the CPU is read from /proc/cpuinfo where there is one.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

_CPUINFO_KEYS = {"model name": "cpu", "cpu family": "family", "model": "model", "cpu MHz": "mhz"}


def cpu_description(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """The first CPU's model name, family, model and clock (Linux); elsewhere platform's processor name."""
    info: dict[str, Any] = {}
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.split("\n\n", 1)[0].splitlines():
        key, _, value = line.partition(":")
        name = _CPUINFO_KEYS.get(key.strip())
        if name and value.strip():
            info[name] = value.strip()
    if "mhz" in info:
        info["mhz"] = round(float(info["mhz"]))
    info.setdefault("cpu", platform.processor() or platform.machine() or "unknown CPU")
    return info


def describe_machine() -> dict[str, Any]:
    """CPU, core count, torch version and threads, and the CUDA device when one is visible."""
    import torch

    info = {**cpu_description(), "cpus": os.cpu_count(), "torch": torch.__version__,
            "threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def machine_summary(info: dict[str, Any]) -> str:
    """One line: 'AMD EPYC (family 23 model 1, 1996 MHz), 2 CPUs, torch 2.14.1, 2 threads[, GPU ...]'."""
    detail = ", ".join(part for part in (
        f"family {info['family']} model {info['model']}" if "family" in info and "model" in info else "",
        f"{info['mhz']} MHz" if "mhz" in info else "") if part)
    line = f"{info.get('cpu', 'unknown CPU')}{f' ({detail})' if detail else ''}, {info.get('cpus')} CPUs"
    if "torch" in info:
        line += f", torch {info['torch']}, {info.get('threads')} threads"
    if info.get("gpu"):
        line += f", GPU {info['gpu']}"
    return line


def checked_device(name: str | None):
    """``name`` as a torch device that can run here (None: cuda when available, else cpu); a
    ValueError saying why not (its caller names the key), before anything is loaded or written."""
    import torch

    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as error:   # torch.device("gpu") raises RuntimeError
        raise ValueError(f"not a torch device ({str(error).splitlines()[0]})") from error
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("CUDA is not available here")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def run_evaluation_device(cfg):
    """Where mtc-train evaluated the run of ``cfg`` after its fit, if that can run here: the CPU for
    ``trainer.accelerator=cpu``, else cuda when available. mtc-eval's default device, so that it
    reproduces the run's table: a CPU run on a machine with a GPU was evaluated again on CUDA, whose
    kernels sum in other orders."""
    import torch

    accelerator = str((cfg.get("trainer") or {}).get("accelerator", "auto"))
    return torch.device("cpu") if accelerator == "cpu" else checked_device(None)


def apply_run_torch_flags(cfg) -> None:
    """The process-wide torch flags that mtc-train's Trainer set from the run's ``trainer.deterministic``
    and ``trainer.benchmark`` (as Lightning sets them), for mtc-eval, which builds no Trainer. On a GPU
    deterministic mode also switches mtc to its deterministic kernels (:mod:`mtc.models.deterministic`):
    without it mtc-eval evaluated a deterministic run with other kernels than the run's evaluation."""
    import os

    import torch

    trainer = cfg.get("trainer") or {}
    deterministic, benchmark = trainer.get("deterministic"), trainer.get("benchmark")
    if deterministic and benchmark is None:
        benchmark = False
    if benchmark is not None:
        torch.backends.cudnn.benchmark = bool(benchmark)
    if deterministic == "warn":
        torch.use_deterministic_algorithms(True, warn_only=True)
    elif isinstance(deterministic, bool):
        torch.use_deterministic_algorithms(deterministic)
    if deterministic:
        os.environ["CUBLAS_WORKSPACE_CONFIG"] = ":4096:8"  # cuBLAS's reproducible workspace, as Lightning sets it
