"""scripts/device: the prepared checks of a GPU session must not fail on a typo, since a session has
one short try. The whole script runs on a CPU with DRY_RUN=1 (about 4 minutes, by hand); here: its
shell parses, and every flag it hands to a benchmark script is one that script accepts."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


@pytest.mark.parametrize("name", ["checks.sh", "prepare.sh"])
def test_the_device_scripts_parse(name):
    result = subprocess.run(["bash", "-n", str(SCRIPTS / "device" / name)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("bench, array", [("bench_cascade.py", "cascade_args"), ("bench_loader.py", "loader_args")])
def test_the_flags_handed_to_the_benchmarks_exist(bench, array):
    checks = (SCRIPTS / "device" / "checks.sh").read_text()
    # The flags of its argument arrays (DRY_RUN's and the GPU's) and of the call, continuation line included.
    handed = " ".join(re.findall(rf"{array}=\(([^)]*)\)", checks))
    call = re.search(rf"scripts/{bench}(.*\\\n.*|.*)", checks)
    flags = set(re.findall(r"--[a-z][a-z-]*", handed + " " + (call.group(1) if call else "")))
    assert "--preset" in flags and "--device" in flags, flags
    usage = subprocess.run([sys.executable, str(SCRIPTS / bench), "--help"], capture_output=True, text=True,
                           timeout=120).stdout
    assert not {flag for flag in flags if flag not in usage}, usage


def test_only_selects_steps_by_name_prefix():
    checks = (SCRIPTS / "device" / "checks.sh").read_text()
    selected = re.search(r"^selected\(\) \{.*?^\}", checks, re.S | re.M).group(0)
    probe = "; ".join(f"selected {name} && echo {name}" for name in
                      ["environment", "bench_cascade", "train_2d3d2d3d", "deterministic_1", "deterministic_repeats"])
    result = subprocess.run(["bash", "-c", f"{selected}\nONLY='environment deterministic'; {probe}; true"],
                            capture_output=True, text=True)
    assert result.stdout.split() == ["environment", "deterministic_1", "deterministic_repeats"], result


def test_the_paper_presets_train_on_a_cpu_with_a_batch_its_memory_holds(monkeypatch):
    """A paper-preset training step of 8 needs ~20 GB of host memory: `bench_loader.py --preset paper`
    on the 24 GB development machine was ended by the kernel's OOM killer. On a CPU the benchmarks'
    paper presets step on 2 unless told otherwise; on a GPU, and for the small preset, on the preset's 8."""
    import torch

    monkeypatch.syspath_prepend(str(SCRIPTS))
    from bench_cascade import CPU_PAPER_BATCH, default_batch_size

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert default_batch_size(cpu, "paper") == default_batch_size(cpu, "paper-synthetic") == CPU_PAPER_BATCH == 2
    assert default_batch_size(cuda, "paper") is None and default_batch_size(cpu, "small") is None
