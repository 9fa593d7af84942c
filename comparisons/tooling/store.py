"""The results store: one SQLite row per finished cell, written the moment it ends.

``RUN_DIR/results.sqlite`` holds table ``cells``: one row per grid cell keyed by the
cell's identity hash, inserted (or replaced, when a failed cell is retried) in its own
transaction. SQLite's atomic commit means a SIGKILL at any moment leaves every
committed row intact and never half a row; ``synchronous=FULL`` makes each commit
durable before the next cell starts. Experiment records (E1, E2) go to ``records`` as
JSON. Only the driver process writes.
"""

from __future__ import annotations

import csv
import json
import sqlite3
from pathlib import Path
from typing import Any

__all__ = ["COLUMNS", "ResultStore"]

# Column -> SQL type, in the order of the schema (plus identity and parameters).
COLUMNS: dict[str, str] = {
    "cell_key": "TEXT PRIMARY KEY",
    "experiment": "TEXT",
    "kind": "TEXT",
    "solver": "TEXT",
    "loss": "TEXT",
    "model": "TEXT",
    "n_train": "INTEGER",
    "seed": "INTEGER",
    "instance_seed": "INTEGER",
    "noise": "REAL",
    "decide": "TEXT",
    "reference": "TEXT",
    "regret": "REAL",
    "seed_regret": "REAL",
    "value": "REAL",
    "reference_value": "REAL",
    "abs_regret": "REAL",
    "mse": "REAL",
    "n_excluded": "INTEGER",
    "n_samples": "INTEGER",
    "scale": "REAL",
    "train_seconds": "REAL",
    "forward_ms": "REAL",
    "backward_ms": "REAL",
    "best_epoch": "INTEGER",
    "best_val_value": "REAL",
    "status": "TEXT",
    "error": "TEXT",
    "started_at": "TEXT",
    "finished_at": "TEXT",
    "params": "TEXT",
}


class ResultStore:
    """SQLite results of one run directory."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = sqlite3.connect(self.path, timeout=30.0)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        cols = ", ".join(f"{name} {tp}" for name, tp in COLUMNS.items())
        with self._conn:
            self._conn.execute(f"CREATE TABLE IF NOT EXISTS cells ({cols})")
            self._conn.execute("CREATE TABLE IF NOT EXISTS records (id INTEGER PRIMARY KEY "
                               "AUTOINCREMENT, experiment TEXT, record TEXT)")

    def close(self) -> None:
        """Close the connection."""
        self._conn.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ cells
    def write_cell(self, row: dict[str, Any]) -> None:
        """Insert or replace one cell's row in its own transaction."""
        unknown = set(row) - set(COLUMNS)
        if unknown:
            raise ValueError(f"row: unknown column(s) {', '.join(sorted(unknown))}")
        names = list(row)
        marks = ", ".join("?" for _ in names)
        values = [json.dumps(v, sort_keys=True) if isinstance(v, dict) else v
                  for v in row.values()]
        with self._conn:
            self._conn.execute(
                f"INSERT OR REPLACE INTO cells ({', '.join(names)}) VALUES ({marks})", values)

    def finished_keys(self) -> set[str]:
        """Keys of cells that finished successfully (resume skips these)."""
        cur = self._conn.execute("SELECT cell_key FROM cells WHERE status = 'ok'")
        return {r[0] for r in cur}

    def rows(self, status: str | None = None) -> list[dict[str, Any]]:
        """All cell rows as dicts (``params`` decoded), optionally of one status."""
        query = "SELECT * FROM cells" + (" WHERE status = ?" if status else "")
        cur = self._conn.execute(query + " ORDER BY rowid", (status,) if status else ())
        names = [d[0] for d in cur.description]
        out = []
        for values in cur:
            row = dict(zip(names, values, strict=True))
            if row.get("params"):
                row["params"] = json.loads(row["params"])
            out.append(row)
        return out

    def integrity(self) -> str:
        """``PRAGMA integrity_check`` ("ok" when the file is sound)."""
        return str(self._conn.execute("PRAGMA integrity_check").fetchone()[0])

    # ---------------------------------------------------------------- records
    def write_records(self, experiment: str, records: list[dict[str, Any]]) -> None:
        """Replace the stored records of ``experiment`` with ``records`` (one transaction)."""
        with self._conn:
            self._conn.execute("DELETE FROM records WHERE experiment = ?", (experiment,))
            self._conn.executemany(
                "INSERT INTO records (experiment, record) VALUES (?, ?)",
                [(experiment, json.dumps(r, sort_keys=True)) for r in records])

    def records(self, experiment: str) -> list[dict[str, Any]]:
        """The stored records of ``experiment``."""
        cur = self._conn.execute("SELECT record FROM records WHERE experiment = ? ORDER BY id",
                                 (experiment,))
        return [json.loads(r[0]) for r in cur]

    def experiments(self) -> list[str]:
        """Experiments with stored records."""
        return [r[0] for r in self._conn.execute(
            "SELECT DISTINCT experiment FROM records ORDER BY experiment")]

    # -------------------------------------------------------------------- CSV
    def export_csv(self, path: str | Path) -> Path:
        """Write every cell row to ``path`` as CSV (``params`` as JSON); returns the path."""
        path = Path(path)
        rows = self.rows()
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(COLUMNS))
            writer.writeheader()
            for row in rows:
                row = dict(row)
                row["params"] = json.dumps(row["params"], sort_keys=True)
                writer.writerow(row)
        return path
