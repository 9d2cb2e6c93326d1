"""Run directories: one set of rules for starting, resuming and refusing every long run.

A long run (Stage 1, pretraining, ``pretrain-wm``, a robustness record) lives in a directory
whose ``config.json`` records what started it. Opening the directory again follows these rules,
the same for every run kind:

- **missing or empty**: created; the run starts fresh;
- **holds a run of this kind with the same key** (the settings that decide the result): resumed
  when ``resume`` is given, else refused with "pass --resume to continue it";
- **holds a run of this kind with another key**: refused, naming the fields that differ; fields
  listed in ``extendable`` may change on resume (Stage 1's ``iterations``: more iterations extend
  a run, and nothing else it computed changes);
- **holds anything else** (files, no config.json of this kind): refused, never overwritten.

``--resume`` of a directory that does not exist starts it fresh (``missing_ok``) or is refused.
Each caller keeps its own config layout: ``key_of`` reads the key out of a stored
``config.json`` (``None``: not a run of this kind), so directories written before this module
still open.

:func:`fresh_dir` is the rule for one-shot outputs (``swaap poison``, ``swaap defend``): an
existing non-empty directory is refused unless ``--overwrite`` is given.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swaap.utils.io import atomic_write_json

CONFIG = "config.json"


class RunDirError(FileExistsError, ValueError):
    """A run directory that cannot be opened as asked (another run, another config, not a run).
    Both a :class:`FileExistsError` and a :class:`ValueError`, as the callers raised before."""


class RunDirMissing(FileNotFoundError, ValueError):
    """``--resume`` of a run directory that does not exist (where that is refused)."""


@dataclass(frozen=True)
class RunDir:
    """An opened run directory."""

    path: Path
    """The directory (it exists)."""
    resumed: bool
    """Whether it held a run of this kind that is being continued."""
    record: dict[str, Any] = field(default_factory=dict)
    """The ``config.json`` found there (empty for a fresh run)."""
    restarted: bool = False
    """A run of this kind that stopped before its first checkpoint, started over (``resume``
    with ``started`` false)."""

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG

    def write_config(self, record: Mapping[str, Any]) -> None:
        """Write ``config.json`` atomically."""
        atomic_write_json(dict(record), self.config_path)


def read_config(path: str | os.PathLike) -> dict[str, Any] | None:
    """The ``config.json`` of run directory ``path`` (``None`` when there is none or it is not
    a JSON object)."""
    p = Path(path) / CONFIG
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def key_in(field: str, *beside: str) -> Callable[[dict[str, Any]], dict[str, Any] | None]:
    """A ``key_of`` for records that keep the key as the dict ``record[field]``, with the
    top-level entries ``beside`` (e.g. the victim's sha256) added to it; a record without that
    dict is not a run of the kind."""

    def key_of(record: dict[str, Any]) -> dict[str, Any] | None:
        key = record.get(field)
        if not isinstance(key, dict):
            return None
        return {**key, **{b: record.get(b) for b in beside}}

    return key_of


def differing_fields(
    want: Mapping[str, Any], have: Mapping[str, Any], ignore: Iterable[str] = ()
) -> list[str]:
    """The keys whose values differ between ``want`` and ``have`` (compared as JSON), sorted."""
    skip = set(ignore)
    norm_w = json.loads(json.dumps(dict(want), default=str))
    norm_h = json.loads(json.dumps(dict(have), default=str))
    return sorted(
        k for k in set(norm_w) | set(norm_h) if k not in skip and norm_w.get(k) != norm_h.get(k)
    )


def _is_empty(path: Path) -> bool:
    return not path.exists() or (path.is_dir() and not any(path.iterdir()))


def open_run_dir(
    path: str | os.PathLike,
    *,
    kind: str,
    key: Mapping[str, Any],
    key_of: Callable[[dict[str, Any]], Mapping[str, Any] | None],
    resume: bool,
    flag: str = "--run-dir",
    extendable: Iterable[str] = (),
    missing_ok: bool = True,
    started: Callable[[Path], bool] | None = None,
    error: type[Exception] = RunDirError,
) -> RunDir:
    """Open run directory ``path`` of run kind ``kind`` by the module's rules.

    ``key`` is this run's key; ``key_of(record)`` the key of a stored ``config.json`` (``None``
    when the record is not a ``kind`` run); ``flag`` the option that picks another directory
    (named in the messages); ``error`` the exception class raised (its message is one line).
    ``started(path)``, where given, tells whether a run got past its first checkpoint: one that
    did not has nothing to resume, so ``resume`` starts it over (:attr:`RunDir.restarted`) and
    no ``resume`` is refused."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise error(f"{flag} {path} is a file, not a directory")
    if _is_empty(path):
        if resume and not missing_ok and not path.exists():
            raise RunDirMissing(
                f"--resume given but the run directory {path} does not exist; run without "
                "--resume to start it"
            )
        path.mkdir(parents=True, exist_ok=True)
        return RunDir(path, resumed=False)
    record = read_config(path)
    have = key_of(record) if record is not None else None
    if have is None:
        raise error(
            f"{path} is not empty and is not a swaap {kind} run (no {kind} {CONFIG}); it is "
            f"never overwritten: use another {flag}"
        )
    differ = differing_fields(key, have, ignore=extendable)
    if differ:
        raise error(
            f"{path} holds a {kind} run with other settings ({', '.join(differ)}); resume it "
            f"with the same settings or use another {flag}"
        )
    if started is not None and not started(path):
        if not resume:
            raise error(
                f"{path} holds a {kind} run that stopped before its first checkpoint; pass "
                f"--resume to start it over from step 0, or another {flag}"
            )
        return RunDir(path, resumed=False, record=record, restarted=True)
    if not resume:
        raise error(f"{path} holds a {kind} run; pass --resume to continue it or another {flag}")
    return RunDir(path, resumed=True, record=record)


def fresh_dir(path: str | os.PathLike, overwrite: bool, flag: str = "--out") -> Path:
    """Output directory ``path`` of a one-shot command: created; an existing non-empty one is
    refused unless ``overwrite`` (``--overwrite``)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{flag} {out} is a file, not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; pass --overwrite or another {flag}")
    out.mkdir(parents=True, exist_ok=True)
    return out
