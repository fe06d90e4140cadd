"""The local-disk result store: unguessable ids, TTL, size cap, refusal of path tricks."""

from __future__ import annotations

import time

import pytest

from service.storage.store import LocalDiskStore, StoreFullError, new_result_id, valid_id


def test_ids_are_unguessable_and_validated():
    ids = {new_result_id() for _ in range(1000)}
    assert len(ids) == 1000
    assert all(valid_id(i) and len(i) >= 22 for i in ids)
    for bad in ("../etc", "a/b", "", "short", "x" * 65, "..%2f" * 6, "abc def ghi jkl mno pqr"):
        assert not valid_id(bad)


def test_put_get_delete(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=10**6)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "result.json", b"{}")
    assert store.get(rid, "result.json") == b"{}"
    assert store.get(rid, "missing.bin") is None
    assert store.get(rid, "../../etc/passwd") is None
    with pytest.raises(ValueError):
        store.put(rid, "../escape", b"x")
    assert store.delete(rid)
    assert not store.exists(rid) and store.get(rid, "result.json") is None
    assert not store.delete(rid)
    assert list(tmp_path.iterdir()) == []


def test_ttl_expires_results(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=0.2, max_bytes=10**6)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "a.bin", b"123")
    store.put(rid, "result.json", b"{}")
    assert store.exists(rid)
    time.sleep(0.3)
    assert store.get(rid, "a.bin") is None
    assert not (tmp_path / rid).exists()


def test_ttl_runs_from_the_finished_result_not_the_job_start(tmp_path):
    """A job running longer than the TTL keeps its entry, and its result then lives a whole TTL, also after a
    restart."""
    store = LocalDiskStore(tmp_path, ttl_s=0.3, max_bytes=10**6)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "hand0.npz", b"123")
    time.sleep(0.5)  # the job is still running, past the TTL
    assert store.sweep() == 0 and store.exists(rid)
    store.put(rid, "hand0_labels.nii.gz", b"456")
    store.put(rid, "result.json", b"{}")
    time.sleep(0.15)
    assert store.get(rid, "result.json") == b"{}"
    assert LocalDiskStore(tmp_path, ttl_s=0.3, max_bytes=10**6).get(rid, "hand0.npz") == b"123"
    time.sleep(0.25)
    assert not store.exists(rid)


def test_a_result_larger_than_the_cap_is_refused_not_stored_and_lost(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=20_000)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "hand0.npz", bytes(12_000))
    with pytest.raises(StoreFullError):
        store.put(rid, "hand0_labels.nii.gz", bytes(12_000))
    store.put(rid, "error.json", b'{"error": "store_full"}')  # the failure can always be recorded
    assert store.get(rid, "error.json") is not None and store.get(rid, "hand0_labels.nii.gz") is None


def test_a_blob_made_on_first_read_never_evicts_its_own_result(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=30_000)
    old, new = new_result_id(), new_result_id()
    for rid in (old, new):
        store.create(rid)
        store.put(rid, "result.json", bytes(9_000))
        time.sleep(0.01)
    store.put(old, "hand0_mesh.glb", bytes(14_000))  # the oldest result, pushed over the cap by its own GET
    deadline = time.monotonic() + 5
    while store.total_bytes > 30_000 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert store.exists(old) and store.get(old, "hand0_mesh.glb") is not None
    assert not store.exists(new)


def test_size_cap_evicts_oldest_first(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=25_000)
    ids = []
    for _ in range(5):
        rid = new_result_id()
        store.create(rid)
        store.put(rid, "blob.bin", bytes(10_000))
        store.put(rid, "result.json", b"{}")  # finished: evictable
        ids.append(rid)
        time.sleep(0.01)
    deadline = time.monotonic() + 5
    while store.total_bytes > 25_000 and time.monotonic() < deadline:  # the evictor runs in the background
        time.sleep(0.01)
    assert store.total_bytes <= 25_000
    assert store.exists(ids[-1]) and store.exists(ids[-2])
    assert not store.exists(ids[0])


def test_survives_restart_and_drops_half_written(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=10**6)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "result.json", b"{}")
    broken = tmp_path / new_result_id()
    broken.mkdir()  # no metadata: a crash mid-create
    again = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=10**6)
    assert again.get(rid, "result.json") == b"{}"
    assert not broken.exists()


def test_results_being_written_are_not_evicted(tmp_path):
    store = LocalDiskStore(tmp_path, ttl_s=60, max_bytes=15_000)
    writing = new_result_id()
    store.create(writing)
    store.put(writing, "hand0.npz", bytes(8_000))  # no result.json yet: still being produced
    time.sleep(0.01)
    done = new_result_id()
    store.create(done)
    store.put(done, "result.json", bytes(9_000))
    store.put(writing, "hand0_labels.nii.gz", bytes(100))  # over the cap: eviction must spare "writing"
    deadline = time.monotonic() + 5
    while store.exists(done) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert store.exists(writing) and not store.exists(done)
