"""The ledger: one SQLite file per workspace recording what happened to every item.

Table ``entries`` holds the latest outcome per (stage, item); table ``history`` keeps every
attempt. Only the driver process writes (workers return results), so there is a single
writer; each record is one transaction, so a killed run leaves every row either fully
written or absent. A stage's outputs are made durable *before* its 'done' row is written:
a 'done' row therefore always means complete outputs.

Statuses: ``done`` (outputs complete), ``filtered`` (deliberately dropped: refused input,
filtered clip; with the reason), ``failed`` (with the error; retried on the next run).
Anything without a row is ``pending``.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DONE, FILTERED, FAILED, PENDING = "done", "filtered", "failed", "pending"
FINAL = (DONE, FILTERED)

SCHEMA = """
CREATE TABLE IF NOT EXISTS entries (
    stage TEXT NOT NULL,
    item TEXT NOT NULL,          -- video_id or clip_id
    video_id TEXT NOT NULL,
    kind TEXT NOT NULL,          -- 'video' or 'clip'
    status TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    figures TEXT NOT NULL DEFAULT '{}',   -- JSON object of key figures
    started REAL NOT NULL,
    seconds REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 1,
    PRIMARY KEY (stage, item)
);
CREATE TABLE IF NOT EXISTS history (
    stage TEXT NOT NULL, item TEXT NOT NULL, status TEXT NOT NULL, reason TEXT NOT NULL,
    started REAL NOT NULL, seconds REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS entries_video ON entries (video_id);
"""


@dataclass
class Entry:
    stage: str
    item: str
    video_id: str
    kind: str
    status: str
    reason: str = ""
    figures: dict[str, Any] = field(default_factory=dict)
    started: float = 0.0
    seconds: float = 0.0
    attempts: int = 1


class Ledger:
    """Read and write ledger rows. Cheap to open; use as a context manager or close()."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, timeout=60, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Ledger":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def record(self, stage: str, item: str, video_id: str, kind: str, status: str, reason: str = "",
               figures: dict[str, Any] | None = None, started: float | None = None, seconds: float = 0.0) -> None:
        if status not in (DONE, FILTERED, FAILED):
            raise ValueError(f"unknown ledger status {status!r}")
        started = time.time() if started is None else started
        figs = json.dumps(figures or {}, sort_keys=True, default=_jsonable)
        with self._db:  # one transaction: both tables or neither
            self._db.execute("BEGIN IMMEDIATE")
            prev = self._db.execute("SELECT attempts FROM entries WHERE stage=? AND item=?", (stage, item)).fetchone()
            attempts = (prev[0] + 1) if prev else 1
            self._db.execute(
                "INSERT OR REPLACE INTO entries VALUES (?,?,?,?,?,?,?,?,?,?)",
                (stage, item, video_id, kind, status, reason, figs, started, seconds, attempts))
            self._db.execute("INSERT INTO history VALUES (?,?,?,?,?,?)", (stage, item, status, reason, started, seconds))

    def get(self, stage: str, item: str) -> Entry | None:
        row = self._db.execute("SELECT * FROM entries WHERE stage=? AND item=?", (stage, item)).fetchone()
        return _entry(row) if row else None

    def status(self, stage: str, item: str) -> str:
        e = self.get(stage, item)
        return e.status if e else PENDING

    def entries(self, stage: str | None = None, video_id: str | None = None) -> list[Entry]:
        sql, args = "SELECT * FROM entries WHERE 1=1", []
        if stage:
            sql += " AND stage=?"
            args.append(stage)
        if video_id:
            sql += " AND video_id=?"
            args.append(video_id)
        return [_entry(r) for r in self._db.execute(sql + " ORDER BY video_id, item, started", args)]

    def forget(self, stage: str, item: str) -> None:
        """Drop the latest outcome (used before a forced re-run of the item)."""
        with self._db:
            self._db.execute("DELETE FROM entries WHERE stage=? AND item=?", (stage, item))

    def forget_downstream(self, stages: list[str], video_id: str | None = None, item: str | None = None) -> int:
        """Drop later stages' outcomes that depended on work just redone: every entry of the
        video (its clips too) for a video-level redo, or of the one clip for a clip-level one."""
        if not stages:
            return 0
        marks = ",".join("?" * len(stages))
        col, val = ("video_id", video_id) if item is None else ("item", item)
        with self._db:
            cur = self._db.execute(f"DELETE FROM entries WHERE stage IN ({marks}) AND {col}=?", (*stages, val))
        return cur.rowcount

    def history(self, stage: str, item: str) -> list[tuple[str, str]]:
        return list(self._db.execute(
            "SELECT status, reason FROM history WHERE stage=? AND item=? ORDER BY rowid", (stage, item)))


def _entry(row: tuple) -> Entry:
    return Entry(stage=row[0], item=row[1], video_id=row[2], kind=row[3], status=row[4], reason=row[5],
                 figures=json.loads(row[6]), started=row[7], seconds=row[8], attempts=row[9])


def _jsonable(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)
