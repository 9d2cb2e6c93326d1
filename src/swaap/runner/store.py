"""The results store: every evaluated row of every experiment in one SQLite table."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

__all__ = ["ResultStore", "StoreError", "COLUMNS"]


class StoreError(sqlite3.DatabaseError):
    """A results store file that SQLite cannot use (not a database, corrupt, unreadable)."""


#: (column, SQL type); rows carry more keys, kept in the ``extra`` JSON column
COLUMNS: list[tuple[str, str]] = [
    ("name", "TEXT"),
    ("task", "TEXT"),
    ("victim", "TEXT"),
    ("seed", "INTEGER"),
    ("method", "TEXT"),
    ("alpha", "REAL"),
    ("poison_ratio", "REAL"),
    ("return_mean", "REAL"),
    ("return_std", "REAL"),
    ("success_rate", "REAL"),  # NULL for suites without success (DMC)
    ("delta_d", "REAL"),
    ("delta_d_ref", "REAL"),
    ("delta_m", "REAL"),
    ("delta_m_ref", "REAL"),
    ("distance_to_target", "REAL"),
    # the poisoned buffer's stealth against ψ0 (swaap.runner.pipeline.STEALTH_COLUMNS)
    ("delta_d_poisoned", "REAL"),
    ("delta_d_ref_poisoned", "REAL"),
    ("residual_auc_psi0", "REAL"),
    ("residual_tpr_psi0", "REAL"),
    ("residual_fpr_psi0", "REAL"),
    ("cusum_auc_psi0", "REAL"),
    ("eval_episodes", "INTEGER"),
    ("plan_samples", "INTEGER"),
    ("plan_horizon", "INTEGER"),
    ("plan_iterations", "INTEGER"),
    ("finetune_epochs", "INTEGER"),
    ("total_wall_time_s", "REAL"),
    ("config_hash", "TEXT"),
]
#: a row's key: its experiment's config hash, its method and ``alpha_key``: α (empty for none),
#: and for a transfer row (``source_task`` set: a multi-task victim attacked on one task and
#: evaluated on another) ``@`` and the evaluated task, so an experiment's rows stay apart
_KEY = ("config_hash", "method", "alpha_key")


def row_key(row: dict[str, Any]) -> str:
    """The ``alpha_key`` column of ``row`` (see :data:`_KEY`)."""
    key = "" if row.get("alpha") is None else repr(float(row["alpha"]))
    src = row.get("source_task")
    if src and row.get("task") != src:
        key += f"@{row['task']}"
    return key


class ResultStore:
    """``upsert(row)`` / ``rows(**filters)``; a row is identified by (config hash, method, α)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = None
        try:
            self.db = sqlite3.connect(self.path, timeout=60)
            self._create()
            self.db.execute("SELECT * FROM results LIMIT 1").fetchall()  # a readable table
        except sqlite3.DatabaseError as e:
            if self.db is not None:
                self.db.close()
            if "locked" in str(e):  # busy past the timeout: a good store, another writer
                raise
            raise StoreError(
                f"{self.path} is not a swaap results database ({e}); move it aside (e.g. "
                f"mv {self.path} {self.path}.bad) and re-run the same `swaap run` commands: "
                "their finished stages are skipped and every result row is written again"
            ) from e

    def _create(self) -> None:
        cols = ", ".join(f"{c} {t}" for c, t in COLUMNS)
        self.db.execute(
            f"CREATE TABLE IF NOT EXISTS results ({cols}, alpha_key TEXT, extra TEXT, "
            "PRIMARY KEY (config_hash, method, alpha_key))"
        )
        # a store written by an older swaap lacks the newer columns: add them (NULL there)
        have = {r[1] for r in self.db.execute("PRAGMA table_info(results)")}
        for c, t in COLUMNS:
            if c not in have:
                self.db.execute(f"ALTER TABLE results ADD COLUMN {c} {t}")
        self.db.commit()

    def upsert(self, row: dict[str, Any]) -> None:
        for k in ("config_hash", "method"):
            if not row.get(k):
                raise ValueError(f"a result row needs {k!r}")
        values = [row.get(c) for c, _ in COLUMNS]
        extra = {k: v for k, v in row.items() if k not in dict(COLUMNS)}
        alpha_key = row_key(row)
        names = [c for c, _ in COLUMNS] + ["alpha_key", "extra"]
        marks = ", ".join("?" * len(names))
        self.db.execute(
            f"INSERT OR REPLACE INTO results ({', '.join(names)}) VALUES ({marks})",
            [*values, alpha_key, json.dumps(extra, default=str)],
        )
        self.db.commit()

    def rows(self, **filters: Any) -> list[dict[str, Any]]:
        where = " AND ".join(f"{k} = ?" for k in filters)
        sql = "SELECT * FROM results" + (f" WHERE {where}" if where else "")
        cur = self.db.execute(sql, list(filters.values()))
        names = [d[0] for d in cur.description]
        out = []
        for rec in cur.fetchall():
            r = dict(zip(names, rec, strict=True))
            r.update(json.loads(r.pop("extra") or "{}"))
            r.pop("alpha_key", None)
            out.append(r)
        return out

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
