"""Result store: an interface and the embedded default, a local-disk store with a TTL and a size cap.

A result is a set of named blobs (``result.json``, ``hand0.npz``, ``hand0_mesh.glb``, ...) under an id that
cannot be guessed (``secrets.token_urlsafe``, 128 bits). Another backend (S3-compatible object storage)
implements :class:`ResultStore` with the same names as object keys ``{id}/{name}``.
"""

from __future__ import annotations

import abc
import itertools
import json
import os
import re
import secrets
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{22,64}$")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_META = ".meta.json"


def new_result_id() -> str:
    """A fresh, unguessable id (22 URL-safe characters, 128 random bits)."""
    return secrets.token_urlsafe(16)


def valid_id(result_id: str) -> bool:
    return bool(ID_PATTERN.match(result_id))


class StoreFullError(Exception):
    """A result would be larger than the whole store may hold (the service answers 507 ``store_full``)."""


class ResultStore(abc.ABC):
    """Where results live between the POST that makes them and the GETs that fetch them."""

    ttl_s: float

    @abc.abstractmethod
    def create(self, result_id: str) -> float:
        """Reserve ``result_id``; returns its expiry time (Unix seconds)."""

    @abc.abstractmethod
    def put(self, result_id: str, name: str, data: bytes) -> None:
        """Store one blob of a result (replacing any blob of that name)."""

    @abc.abstractmethod
    def get(self, result_id: str, name: str) -> bytes | None:
        """A blob, or None if the result or blob does not exist (or has expired)."""

    @abc.abstractmethod
    def exists(self, result_id: str) -> bool:
        """Whether the result exists and has not expired."""

    @abc.abstractmethod
    def delete(self, result_id: str) -> bool:
        """Remove a result and all its blobs; False if there was none."""

    @abc.abstractmethod
    def sweep(self) -> int:
        """Drop expired results and, oldest first, results beyond the size cap; returns how many went."""


@dataclass
class _Entry:
    created: float
    expires: float
    size: int
    pinned: bool = False  # being written: neither evicted nor expired until its final document is stored


FINAL_BLOBS = frozenset({"result.json", "error.json"})
# Written when an asynchronous job is accepted: a result that has it but no final blob when the store opens was
# cut off by a crash, and its status URL must say so rather than answer 404.
JOB_MARKER = "job.json"


def interrupted_error(result_id: str) -> bytes:
    """The ``error.json`` of an asynchronous job that a restart cut off."""
    return json.dumps(
        {
            "error": "job_interrupted",
            "detail": "the service restarted while this job was running; send the input again",
            "id": result_id,
            "status": "failed",
            "http_status": 500,
        }
    ).encode()


def _meta_bytes(created: float, expires: float) -> bytes:
    return json.dumps({"created": created, "expires": expires}).encode()


class LocalDiskStore(ResultStore):
    """Results as directories ``root/{id}/{name}``.

    A result lives ``ttl_s`` from when its final document (``result.json`` / ``error.json``) is stored, however
    long its job ran. Expiry is checked on every read and by :meth:`sweep`; the size cap by an eviction thread
    that a write over the cap wakes (oldest results first, down to 90 % of the cap, never the one just written),
    and inline only if writes outrun it. A blob that would make its own result larger than the cap is refused
    with :class:`StoreFullError` rather than stored and evicted at once.
    """

    def __init__(self, root: str | os.PathLike[str], *, ttl_s: float, max_bytes: int) -> None:
        self.root = Path(root)
        self.ttl_s = ttl_s
        self.max_bytes = max_bytes
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._total = 0  # sum of the entries' sizes, kept up to date under the lock
        self._tmp_counter = itertools.count()  # unique temporary names per thread (no randomness needed)
        self._load_existing()
        self._total = sum(e.size for e in self._entries.values())
        # Eviction runs in its own thread, woken when a write crosses the cap: deleting hundreds of result
        # directories must not stall the request that happened to cross it.
        self._over_cap = threading.Event()
        self._last_written: str | None = None  # the evictor spares it: its reader is about to fetch it
        self._evictor = threading.Thread(target=self._evict_loop, name="store-evictor", daemon=True)
        self._evictor.start()

    def _load_existing(self) -> None:
        for directory in self.root.iterdir():
            if not (directory.is_dir() and valid_id(directory.name)):
                continue
            try:
                meta = json.loads((directory / _META).read_text())
                created, expires = float(meta["created"]), float(meta["expires"])
                if not any((directory / name).is_file() for name in FINAL_BLOBS):
                    # Cut off by a crash: an asynchronous job's status URL reports it (from now on, for the
                    # TTL); a synchronous request's client saw its connection drop, so its blobs go.
                    if not (directory / JOB_MARKER).is_file():
                        raise ValueError("unfinished synchronous result")
                    (directory / "error.json").write_bytes(interrupted_error(directory.name))
                    expires = time.time() + self.ttl_s
                    self._write_meta(directory, created, expires)
                size = sum(f.stat().st_size for f in directory.iterdir() if f.is_file())
                self._entries[directory.name] = _Entry(created, expires, size)
            except (OSError, ValueError, KeyError, TypeError):
                shutil.rmtree(directory, ignore_errors=True)  # a half-written result from a crash

    @staticmethod
    def _write_meta(directory: Path, created: float, expires: float) -> int:
        meta = _meta_bytes(created, expires)
        (directory / _META).write_bytes(meta)
        return len(meta)

    def _dir(self, result_id: str) -> Path:
        if not valid_id(result_id):
            raise KeyError("not a result id")
        return self.root / result_id

    @property
    def total_bytes(self) -> int:
        return self._total

    def create(self, result_id: str) -> float:
        directory = self._dir(result_id)
        now = time.time()
        entry = _Entry(now, now + self.ttl_s, 0, pinned=True)
        directory.mkdir(parents=True, exist_ok=False)
        entry.size = self._write_meta(directory, entry.created, entry.expires)
        with self._lock:
            self._entries[result_id] = entry
            self._total += entry.size
        return entry.expires

    def put(self, result_id: str, name: str, data: bytes) -> None:
        if not NAME_PATTERN.match(name):
            raise ValueError(f"invalid blob name {name!r}")
        directory = self._dir(result_id)
        with self._lock:
            entry = self._entries.get(result_id)
        if entry is None:
            raise KeyError("no such result in the store")  # no id: this may end up in a log
        target = directory / name
        old = target.stat().st_size if target.exists() else 0
        if name != "error.json" and entry.size + len(data) - old > self.max_bytes:
            raise StoreFullError(
                f"the result needs more than the {self.max_bytes} bytes the result store may hold (STORE_MAX_BYTES)"
            )
        tmp = directory / f".{name}.{threading.get_ident()}.{next(self._tmp_counter)}.tmp"
        tmp.write_bytes(data)
        old = target.stat().st_size if target.exists() else 0
        grown = len(data) - old
        expires = entry.expires
        if name in FINAL_BLOBS:  # the TTL runs from here, not from the job's start
            expires = time.time() + self.ttl_s
            before = len(_meta_bytes(entry.created, entry.expires))
            grown += self._write_meta(directory, entry.created, expires) - before
        os.replace(tmp, target)  # readers never see half a file
        with self._lock:
            if self._entries.get(result_id) is entry:
                entry.size += grown
                self._total += grown
                entry.expires = expires
                if name in FINAL_BLOBS:
                    entry.pinned = False
        self._last_written = result_id
        if self._total > self.max_bytes:
            self._over_cap.set()
            if self._total > self.max_bytes * 1.25:  # writes outpace the evictor: hold this writer back
                self.sweep(keep=result_id, target_bytes=int(self.max_bytes * 0.9))

    def _evict_loop(self) -> None:
        while True:
            self._over_cap.wait()
            self._over_cap.clear()
            try:
                self.sweep(keep=self._last_written, target_bytes=int(self.max_bytes * 0.9))
            except Exception:  # a failed eviction is retried on the next write over the cap
                continue

    def get(self, result_id: str, name: str) -> bytes | None:
        if not (valid_id(result_id) and NAME_PATTERN.match(name)) or not self.exists(result_id):
            return None
        try:
            return (self.root / result_id / name).read_bytes()
        except OSError:
            return None

    def exists(self, result_id: str) -> bool:
        if not valid_id(result_id):
            return False
        with self._lock:
            entry = self._entries.get(result_id)
        if entry is None:
            return False
        if entry.expires < time.time() and not entry.pinned:
            self.delete(result_id)
            return False
        return True

    def delete(self, result_id: str) -> bool:
        if not valid_id(result_id):
            return False
        with self._lock:
            entry = self._entries.pop(result_id, None)
            if entry is not None:
                self._total -= entry.size
        shutil.rmtree(self.root / result_id, ignore_errors=True)
        return entry is not None

    def sweep(self, keep: str | None = None, target_bytes: int | None = None) -> int:
        """Drop expired results, then the oldest until at most ``target_bytes`` (default: the cap) remain.

        Evicting to a bit under the cap when a write crosses it keeps sweeps rare under steady load.
        """
        now = time.time()
        target = self.max_bytes if target_bytes is None else target_bytes
        with self._lock:
            expired = {rid for rid, e in self._entries.items() if e.expires < now and rid != keep and not e.pinned}
            total = sum(e.size for rid, e in self._entries.items() if rid not in expired)
            over = []
            for rid, entry in sorted(self._entries.items(), key=lambda item: item[1].created):
                if total <= target:
                    break
                if rid in expired or rid == keep or entry.pinned:
                    continue
                over.append(rid)
                total -= entry.size
        for rid in [*expired, *over]:
            self.delete(rid)
        return len(expired) + len(over)
