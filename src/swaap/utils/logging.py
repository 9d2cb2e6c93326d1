"""Run logger: one CSV per namespace (``train/``, ``eval/`` ...) plus TensorBoard."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path


class RunLogger:
    """``log({"train/loss": 1.0, ...}, step)`` appends to ``<run_dir>/<namespace>.csv`` and to
    TensorBoard under ``<run_dir>/tb``. On resume, rows past ``resume_step`` are dropped so a
    resumed run's logs read as if it had never stopped."""

    def __init__(self, run_dir: str | os.PathLike, resume_step: int | None = None, tb: bool = True):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._columns: dict[str, list[str]] = {}
        if resume_step is not None:
            for f in self.run_dir.glob("*.csv"):
                self._truncate(f, resume_step)
        self._tb = None
        if tb:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=resume_step)
            except ImportError:  # tensorboard is a dependency, but do not die for a log
                self._tb = None

    @staticmethod
    def _truncate(path: Path, step: int) -> None:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            fields = list(rows[0].keys()) if rows else []
        keep = [r for r in rows if float(r.get("step", 0)) <= step]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            if fields:
                w.writeheader()
                w.writerows(keep)

    def log(self, metrics: dict[str, float], step: int) -> None:
        groups: dict[str, dict[str, float]] = {}
        for key, value in metrics.items():
            ns, _, name = key.partition("/")
            if not name:
                raise ValueError(f"metric key {key!r} needs a namespace, e.g. 'train/{key}'")
            groups.setdefault(ns, {})[name] = value
            if self._tb is not None and isinstance(value, int | float) and math.isfinite(value):
                self._tb.add_scalar(key, value, step)
        for ns, values in groups.items():
            self._write_csv(ns, {"step": step, **values})

    def _write_csv(self, ns: str, row: dict) -> None:
        path = self.run_dir / f"{ns}.csv"
        if ns not in self._columns:
            if path.exists() and path.stat().st_size > 0:
                with open(path, newline="") as f:
                    self._columns[ns] = next(csv.reader(f))
            else:
                self._columns[ns] = list(row.keys())
                with open(path, "w", newline="") as f:
                    csv.writer(f).writerow(self._columns[ns])
        cols = self._columns[ns]
        extra = [k for k in row if k not in cols]
        if extra:  # a new column: rewrite the file with the wider header
            cols.extend(extra)
            with open(path, newline="") as f:
                old = list(csv.DictReader(f))
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=cols)
                w.writeheader()
                w.writerows(old)
        with open(path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=cols).writerow(row)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
