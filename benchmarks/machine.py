"""The machine a benchmark ran on, so every table in ``benchmarks/results/`` says where its
numbers come from. It uses :func:`swaap.utils.io.cpu_info`, the same record every run saves."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from swaap.utils.io import atomic_write_text, cpu_info


def machine_info() -> dict:
    """CPU model, family/model ids, its ISA flags, logical cores, torch, threads, CUDA device."""
    info = {**cpu_info(), "torch": torch.__version__, "threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["cuda"] = torch.cuda.get_device_name(0)
    return info


def machine_line() -> str:
    """One line, e.g. ``machine: AMD EPYC [AuthenticAMD 25 1 1] (avx avx2 fma), 2 cores,
    torch 2.13.0+cpu, 2 threads``."""
    m = machine_info()
    gpu = f", CUDA {m['cuda']}" if "cuda" in m else ""
    return (
        f"machine: {m['cpu_model']} [{m['cpu_id']}] ({' '.join(m['cpu_flags'])}), "
        f"{m['cpu_count']} cores, torch {m['torch']}, {m['threads']} threads{gpu}"
    )


def save_rows(path: Path | None, rows: list[dict]) -> None:
    """Write a benchmark's rows with the machine they ran on to ``path`` (JSON, atomically);
    nothing when ``path`` is None (no ``--json`` given)."""
    if path is None:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json.dumps({"machine": machine_info(), "rows": rows}, indent=2), path)
