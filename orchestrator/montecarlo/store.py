"""The result store: one SQLite database per batch, one row per encounter and run.

Table ``runs`` has the key ``(seed, idx, equipped)`` as its primary key, and rows are
inserted with ``INSERT OR IGNORE``: a chunk that is retried, or an encounter flown again
after a resume, can never add a second row. The columns other than the key and ``status`` /
``error`` are added as the first row that has them arrives (SQLite's ``ALTER TABLE ADD
COLUMN``), so every scalar metric becomes a column without a hand-kept list. Table ``meta``
holds the batch's seed and model, so that ``--resume`` and ``report`` use the same ones.

Only the coordinating process writes (workers return rows), one transaction per chunk, with
the write-ahead log on: a reader (``report``) can read while a batch runs, and a killed
coordinator leaves every committed chunk intact.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator
from pathlib import Path

from orchestrator.montecarlo.rows import KEY

#: The database file in a batch folder.
STORE_NAME = "montecarlo.sqlite"


class StoreError(ValueError):
    """The store is missing, not a Monte Carlo store, or does not match the batch asked for."""


def _sql_type(v: object) -> str:
    if isinstance(v, bool | int):
        return "INTEGER"
    if isinstance(v, float):
        return "REAL"
    return "TEXT"


def _q(name: str) -> str:
    """A quoted column name (every name comes from our own row keys; quoting keeps any of them legal)."""
    return '"' + name.replace('"', '""') + '"'


class ResultStore:
    """The SQLite store of a batch folder.

    Parameters
    ----------
    folder : Path
        The batch folder; the database is ``folder / STORE_NAME``.
    create : bool
        Create the folder and the database if missing; otherwise a missing store is a
        :class:`StoreError`.
    """

    def __init__(self, folder: Path, create: bool = False) -> None:
        self.path = Path(folder) / STORE_NAME
        if not create and not self.path.is_file():
            raise StoreError(
                f"{self.path}: no Monte Carlo store here (run 'uavmpc montecarlo run --out {folder}' first)"
            )
        if create:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, timeout=60.0)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.execute(
                "CREATE TABLE IF NOT EXISTS runs (seed INTEGER NOT NULL, idx INTEGER NOT NULL, "
                "equipped INTEGER NOT NULL, "
                "status TEXT NOT NULL, error TEXT, PRIMARY KEY (seed, idx, equipped))"
            )
            self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self.db.commit()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a usable SQLite store: {exc}") from None
        self.columns = [r[1] for r in self.db.execute("PRAGMA table_info(runs)")]

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- meta -------------------------------------------------------------------------
    def meta(self) -> dict:
        """The batch's metadata (values parsed from JSON)."""
        return {k: json.loads(v) for k, v in self.db.execute("SELECT key, value FROM meta")}

    def set_meta(self, **values: object) -> None:
        with self.db:
            self.db.executemany(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                [(k, json.dumps(v)) for k, v in values.items()],
            )

    # --- rows -------------------------------------------------------------------------
    def write(self, rows: Iterable[dict]) -> int:
        """Insert the rows in one transaction (a row whose key is stored already is skipped).

        Returns
        -------
        int
            How many rows were new.
        """
        rows = list(rows)
        new = 0
        with self.db:
            for row in rows:
                for k, v in row.items():
                    if k not in self.columns:
                        self.db.execute(f"ALTER TABLE runs ADD COLUMN {_q(k)} {_sql_type(v) if v is not None else ''}")
                        self.columns.append(k)
                cols = list(row)
                names, marks = ", ".join(_q(c) for c in cols), ", ".join("?" * len(cols))
                cur = self.db.execute(
                    f"INSERT OR IGNORE INTO runs ({names}) VALUES ({marks})",
                    [row[c] for c in cols],
                )
                new += cur.rowcount
        return new

    def complete_indices(self, seed: int, lo: int, hi: int) -> set[int]:
        """The encounters in ``[lo, hi)`` of ``seed`` that have both runs stored."""
        cur = self.db.execute(
            "SELECT idx FROM runs WHERE seed = ? AND idx >= ? AND idx < ? GROUP BY idx HAVING COUNT(*) = 2",
            (seed, lo, hi),
        )
        return {r[0] for r in cur}

    def count(self, where: str = "1", params: tuple = ()) -> int:
        """Rows matching an SQL condition on the columns."""
        return int(self.db.execute(f"SELECT COUNT(*) FROM runs WHERE {where}", params).fetchone()[0])

    def duplicates(self) -> int:
        """Keys stored more than once (always 0: the primary key forbids it; the tests check it)."""
        q = f"SELECT COUNT(*) FROM (SELECT {', '.join(KEY)} FROM runs GROUP BY {', '.join(KEY)} HAVING COUNT(*) > 1)"
        return int(self.db.execute(q).fetchone()[0])

    def has(self, column: str) -> bool:
        return column in self.columns

    def query(self, sql: str, params: tuple = ()) -> Iterator[tuple]:
        """Rows of an SQL query, streamed from the cursor."""
        yield from self.db.execute(sql, params)
