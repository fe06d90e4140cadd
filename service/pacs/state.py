"""What the bridge knows about each series, in SQLite: processed once, retried with backoff, kept across restarts.

States of a series::

    collecting --(no new instance for series_stable_s)--> pending --(claimed)--> running
    running --(SEG and SR stored in the PACS)--> done
    running --(retryable error, attempts left)--> pending (next_attempt_at = now + backoff)
    running --(permanent error, or no attempts left)--> failed

A bridge that stops while a series is ``running`` finds it there on start and puts it back to ``pending``
(:meth:`StateStore.recover`); ``done`` and ``failed`` series are never picked up again, however often the
PACS reports them. Only UIDs, counts, times and error codes are stored, no patient data.
"""

from __future__ import annotations

import hashlib
import random
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

_SCHEMA = """
CREATE TABLE IF NOT EXISTS series (
    series_uid TEXT PRIMARY KEY,
    study_uid TEXT NOT NULL,
    origin TEXT NOT NULL,
    status TEXT NOT NULL,
    instances INTEGER NOT NULL DEFAULT 0,
    last_change_at REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    next_attempt_at REAL NOT NULL DEFAULT 0,
    result_id TEXT,
    seg_uids TEXT,
    error TEXT,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS series_status ON series (status, next_attempt_at);
"""

COLLECTING, PENDING, RUNNING, DONE, FAILED = "collecting", "pending", "running", "done", "failed"


def series_tag(series_uid: str) -> str:
    """A short, stable name for a series in logs (a hash: the UID itself is not logged)."""
    return hashlib.sha256(series_uid.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class SeriesRecord:
    series_uid: str
    study_uid: str
    origin: str
    status: str
    instances: int
    last_change_at: float
    attempts: int
    next_attempt_at: float
    result_id: str | None
    seg_uids: str | None
    error: str | None

    @property
    def tag(self) -> str:
        return series_tag(self.series_uid)


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff: ``base * 2**(attempt - 1)`` seconds, capped, with +-10% jitter."""

    max_attempts: int = 6
    base_s: float = 30.0
    max_s: float = 3600.0

    def delay(self, attempt: int) -> float:
        delay = min(self.max_s, self.base_s * 2 ** max(attempt - 1, 0))
        return delay * random.uniform(0.9, 1.1)


class StateStore:
    """The series table; safe to use from the bridge loop and the DIMSE receiver threads at once."""

    def __init__(self, path: Path, policy: RetryPolicy | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.policy = policy or RetryPolicy()
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30.0)
        self._db.row_factory = sqlite3.Row
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _write(self, sql: str, args: tuple) -> int:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                cursor = self._db.execute(sql, args)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            return cursor.rowcount

    def get(self, series_uid: str) -> SeriesRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM series WHERE series_uid = ?", (series_uid,)).fetchone()
        return _record(row) if row else None

    def all(self) -> list[SeriesRecord]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM series ORDER BY created_at").fetchall()
        return [_record(r) for r in rows]

    def observe(self, series_uid: str, study_uid: str, origin: str, instances: int, now: float | None = None) -> None:
        """The PACS reports ``instances`` instances in the series (QIDO-RS): new series start collecting; a
        collecting series whose count changed restarts its stability clock."""
        now = time.time() if now is None else now
        self._write(
            "INSERT INTO series (series_uid, study_uid, origin, status, instances, last_change_at, created_at,"
            " updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(series_uid) DO UPDATE SET"
            " last_change_at = CASE WHEN series.instances != excluded.instances THEN excluded.last_change_at"
            " ELSE series.last_change_at END,"
            " instances = CASE WHEN series.status = 'collecting' THEN excluded.instances ELSE series.instances END,"
            " updated_at = excluded.updated_at WHERE series.status = 'collecting'",
            (series_uid, study_uid, origin, COLLECTING, int(instances), now, now, now),
        )

    def add_instance(self, series_uid: str, study_uid: str, origin: str, now: float | None = None) -> bool:
        """One more instance of the series arrived (C-STORE). False when the series is no longer collecting
        (already processed or in progress): the caller drops the instance."""
        now = time.time() if now is None else now
        self._write(
            "INSERT INTO series (series_uid, study_uid, origin, status, instances, last_change_at, created_at,"
            " updated_at) VALUES (?, ?, ?, ?, 1, ?, ?, ?) ON CONFLICT(series_uid) DO UPDATE SET"
            " instances = series.instances + 1, last_change_at = excluded.last_change_at,"
            " updated_at = excluded.updated_at WHERE series.status = 'collecting'",
            (series_uid, study_uid, origin, COLLECTING, now, now, now),
        )
        record = self.get(series_uid)
        return record is not None and record.status == COLLECTING

    def promote_stable(self, stable_s: float, now: float | None = None) -> int:
        """Collecting series unchanged for ``stable_s`` become pending; returns how many."""
        now = time.time() if now is None else now
        return self._write(
            "UPDATE series SET status = 'pending', next_attempt_at = ?, updated_at = ?"
            " WHERE status = 'collecting' AND instances > 0 AND last_change_at <= ?",
            (now, now, now - stable_s),
        )

    def claim(self, now: float | None = None) -> SeriesRecord | None:
        """The next due pending series, marked running (None when nothing is due)."""
        now = time.time() if now is None else now
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                row = self._db.execute(
                    "SELECT * FROM series WHERE status = 'pending' AND next_attempt_at <= ?"
                    " ORDER BY next_attempt_at, created_at LIMIT 1",
                    (now,),
                ).fetchone()
                if row is not None:
                    self._db.execute(
                        "UPDATE series SET status = 'running', attempts = attempts + 1, updated_at = ?"
                        " WHERE series_uid = ?",
                        (now, row["series_uid"]),
                    )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        if row is None:
            return None
        return self.get(row["series_uid"])

    def note_result(self, series_uid: str, result_id: str, now: float | None = None) -> None:
        """The service made ``result_id`` for the series (kept so that a retry can reuse it)."""
        now = time.time() if now is None else now
        self._write(
            "UPDATE series SET result_id = ?, updated_at = ? WHERE series_uid = ?", (result_id, now, series_uid)
        )

    def succeed(self, series_uid: str, result_id: str, seg_uids: list[str], now: float | None = None) -> None:
        now = time.time() if now is None else now
        self._write(
            "UPDATE series SET status = 'done', result_id = ?, seg_uids = ?, error = NULL, updated_at = ?"
            " WHERE series_uid = ?",
            (result_id, " ".join(seg_uids), now, series_uid),
        )

    def fail(self, series_uid: str, error: str, *, retryable: bool, now: float | None = None) -> str:
        """Record a failed attempt; returns the new status (pending with a backoff, or failed)."""
        now = time.time() if now is None else now
        record = self.get(series_uid)
        if record is None:
            return FAILED
        if retryable and record.attempts < self.policy.max_attempts:
            status, next_at = PENDING, now + self.policy.delay(record.attempts)
        else:
            status, next_at = FAILED, record.next_attempt_at
        self._write(
            "UPDATE series SET status = ?, error = ?, next_attempt_at = ?, updated_at = ? WHERE series_uid = ?",
            (status, error[:500], next_at, now, series_uid),
        )
        return status

    def recover(self, now: float | None = None) -> int:
        """Series left running by a bridge that stopped go back to pending (their attempt counts)."""
        now = time.time() if now is None else now
        return self._write(
            "UPDATE series SET status = 'pending', next_attempt_at = ?, updated_at = ? WHERE status = 'running'",
            (now, now),
        )


def _record(row: sqlite3.Row) -> SeriesRecord:
    return SeriesRecord(**{key: row[key] for key in SeriesRecord.__dataclass_fields__})
