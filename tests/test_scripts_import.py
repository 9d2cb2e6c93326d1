"""Every benchmark and script imports against today's package (a renamed module or helper breaks
this, not a run months later)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted(
    p for d in ("benchmarks", "scripts") for p in (ROOT / d).glob("*.py") if p.name != "__init__.py"
)


@pytest.mark.parametrize("path", FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_imports(path, monkeypatch):
    monkeypatch.syspath_prepend(str(path.parent))  # scripts import their neighbours
    monkeypatch.syspath_prepend(str(ROOT))  # benchmarks run as `python -m benchmarks.X`
    spec = importlib.util.spec_from_file_location(f"_check_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)  # the module body only: main() runs under __main__


def test_evaluate_speed_modes_take_a_batch_size(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.evaluate_speed import parse_mode

    assert parse_mode("fused") == ("fused", None) and parse_mode("eager@2") == ("eager", 2)
    for bad in ("fused@0", "fused@x", "eager-w2@2", "slow@2"):
        with pytest.raises(ValueError, match="expected one of"):
            parse_mode(bad)
