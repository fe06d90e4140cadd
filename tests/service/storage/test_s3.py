"""The S3-compatible result store against a real S3 REST server (moto in server mode on a loopback port).

Covers the store itself (put/get/delete, lazy expiry, sweep, size cap, lifecycle rule, an unreachable
endpoint) and the point of it: a result posted through one service instance is fetched through another that
shares the bucket.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.errors import ServiceError
from service.storage.store import new_result_id
from tests.service.conftest import free_port, start_server

if os.environ.get("CI"):  # in CI the scale extra and moto are installed: a missing one is a failure, not a skip
    import boto3  # noqa: F401
    import moto  # noqa: F401
else:
    pytest.importorskip("boto3", reason="needs the scale extra (boto3)")
    pytest.importorskip("moto", reason="needs moto[server] (dev extra)")

from service.storage.s3 import MARKER, S3Store
from tests.service.moto_server import CREDENTIALS, moto_server, s3_settings_env


@pytest.fixture(scope="module")
def s3_endpoint(tmp_path_factory) -> Iterator[str]:
    """``moto.server`` in its own process, speaking the S3 REST protocol on 127.0.0.1."""
    with moto_server(tmp_path_factory.mktemp("moto")) as url:
        yield url


_bucket_counter = iter(range(10**6))


def make_store(endpoint: str, bucket: str | None = None, **kwargs) -> S3Store:
    bucket = bucket or f"piano-test-{os.getpid()}-{next(_bucket_counter)}"
    options = {"ttl_s": 60.0, "max_bytes": 10**6, "create_bucket": True, "region": "us-east-1", **kwargs}
    return S3Store(bucket, endpoint_url=endpoint, **CREDENTIALS, **options)


def keys(store: S3Store) -> list[str]:
    listing = store.client.list_objects_v2(Bucket=store.bucket)
    return sorted(item["Key"] for item in listing.get("Contents", []))


def test_put_get_delete(s3_endpoint):
    store = make_store(s3_endpoint)
    rid = new_result_id()
    expires = store.create(rid)
    assert expires == pytest.approx(time.time() + 60, abs=5)
    store.put(rid, "result.json", b"{}")
    store.put(rid, "hand0.npz", b"\x00" * 1000)
    assert store.get(rid, "result.json") == b"{}"
    assert store.get(rid, "hand0.npz") == b"\x00" * 1000
    assert store.exists(rid)
    assert keys(store) == sorted(f"piano-results/{rid}/{n}" for n in (MARKER, "result.json", "hand0.npz"))
    # Replacing a blob, unknown names, path tricks, the marker itself and unknown ids.
    store.put(rid, "result.json", b'{"v":2}')
    assert store.get(rid, "result.json") == b'{"v":2}'
    assert store.get(rid, "missing.bin") is None
    assert store.get(rid, "../../etc/passwd") is None
    assert store.get(rid, MARKER) is None
    assert store.get("not-an-id", "result.json") is None
    with pytest.raises(ValueError):
        store.put(rid, "../escape", b"x")
    with pytest.raises(KeyError):
        store.put(new_result_id(), "result.json", b"{}")  # never created
    assert store.delete(rid)
    assert not store.exists(rid) and store.get(rid, "result.json") is None
    assert not store.delete(rid)
    assert keys(store) == []


def test_result_written_by_one_store_is_read_by_another(s3_endpoint):
    """Two processes' stores on the same bucket: blobs, expiry and deletion are shared."""
    writer = make_store(s3_endpoint)
    reader = make_store(s3_endpoint, bucket=writer.bucket, create_bucket=False)
    rid = new_result_id()
    writer.create(rid)
    writer.put(rid, "result.json", b'{"id": 1}')
    assert reader.exists(rid)
    assert reader.get(rid, "result.json") == b'{"id": 1}'
    reader.put(rid, "hand0_mesh.glb", b"glTF")  # the reader learns the expiry from the marker
    assert writer.get(rid, "hand0_mesh.glb") == b"glTF"
    assert reader.delete(rid)
    assert writer.get(rid, "result.json") is None
    assert not writer.exists(rid)


def test_lazy_expiry_on_read(s3_endpoint):
    # A TTL long enough that a busy machine still reads the result before it expires (0.6 s was not, once).
    store = make_store(s3_endpoint, ttl_s=2.5)
    other = make_store(s3_endpoint, bucket=store.bucket, create_bucket=False, ttl_s=2.5)
    rid = new_result_id()
    store.create(rid)
    store.put(rid, "result.json", b"{}")
    assert other.get(rid, "result.json") == b"{}"
    time.sleep(2.7)
    # The expiry travels with the object (x-amz-meta-expires): any reader sees it and deletes the result.
    assert other.get(rid, "result.json") is None
    assert keys(store) == []
    assert not store.exists(rid)
    with pytest.raises(KeyError):
        store.put(rid, "late.bin", b"x")


def test_sweep_drops_expired_results_only(s3_endpoint):
    short = make_store(s3_endpoint, ttl_s=1.0)
    old, fresh = new_result_id(), new_result_id()
    short.create(old)
    short.put(old, "a.bin", b"1")
    time.sleep(2.1)  # S3 LastModified has one-second resolution
    short.create(fresh)
    short.put(fresh, "a.bin", b"2")
    assert short.sweep() == 1
    assert short.get(fresh, "a.bin") == b"2"
    assert all(f"/{old}/" not in key for key in keys(short))


def test_size_cap_drops_oldest_results_first(s3_endpoint):
    store = make_store(s3_endpoint, max_bytes=2600)
    ids = [new_result_id() for _ in range(3)]
    for rid in ids:
        store.create(rid)
        store.put(rid, "blob.bin", b"x" * 1000)
        store.put(rid, "result.json", b"{}")
        time.sleep(1.1)  # distinct LastModified seconds, so "oldest" is well defined
    # The third write passed the cap (3 x ~1050 bytes > 2600): the oldest result went, the newest stayed.
    assert not store.exists(ids[0]) and store.get(ids[0], "blob.bin") is None
    assert store.get(ids[1], "blob.bin") == b"x" * 1000
    assert store.get(ids[2], "blob.bin") == b"x" * 1000
    assert store.total_bytes <= 2600
    # A result larger than the cap on its own is still kept while it is being written (keep=...).
    big = new_result_id()
    store.create(big)
    store.put(big, "big.bin", b"y" * 3000)
    assert store.get(big, "big.bin") == b"y" * 3000
    assert not store.exists(ids[1]) and not store.exists(ids[2])


def test_size_cap_spares_a_result_another_job_is_still_writing(s3_endpoint):
    store = make_store(s3_endpoint, max_bytes=2600)
    writing, done = new_result_id(), new_result_id()
    store.create(writing)
    store.put(writing, "hand0.npz", b"w" * 1000)  # the oldest, but its job has not stored result.json yet
    time.sleep(1.1)
    store.create(done)
    store.put(done, "hand0.npz", b"d" * 1000)
    store.put(done, "result.json", b"{}")
    time.sleep(1.1)
    other = make_store(s3_endpoint, bucket=store.bucket, max_bytes=2600)  # another replica
    third = new_result_id()
    other.create(third)
    other.put(third, "hand0.npz", b"t" * 1000)
    assert other.sweep(keep=third) == 1  # its sweep (periodic, or after a write over the cap) finds 3 x 1 kB
    assert store.get(writing, "hand0.npz") == b"w" * 1000
    store.put(writing, "result.json", b"{}")  # so the job finishes its result
    assert store.get(writing, "result.json") == b"{}"
    assert not store.exists(done)  # the finished one went instead


def test_lifecycle_rule_is_merged_with_existing_rules(s3_endpoint):
    store = make_store(s3_endpoint)
    other_rule = {"ID": "someone-elses", "Filter": {"Prefix": "logs/"}, "Status": "Enabled", "Expiration": {"Days": 7}}
    store.client.put_bucket_lifecycle_configuration(Bucket=store.bucket, LifecycleConfiguration={"Rules": [other_rule]})
    again = make_store(s3_endpoint, bucket=store.bucket, ttl_s=36 * 3600.0, lifecycle=True)
    again.install_lifecycle_rule()  # idempotent: one rule per prefix
    rules = {r["ID"]: r for r in store.client.get_bucket_lifecycle_configuration(Bucket=store.bucket)["Rules"]}
    assert set(rules) == {"someone-elses", "piano-serve-result-expiry:piano-results/"}
    ours = rules["piano-serve-result-expiry:piano-results/"]
    assert ours["Expiration"]["Days"] == 3  # 36 h rounded up to 2 days, plus one
    assert ours["Filter"]["Prefix"] == "piano-results/"


def test_unreachable_endpoint_is_a_503(s3_endpoint):
    store = S3Store("b", ttl_s=60, max_bytes=10**6, endpoint_url=f"http://127.0.0.1:{free_port()}", **CREDENTIALS)
    start = time.monotonic()
    with pytest.raises(ServiceError) as info:
        store.create(new_result_id())
    assert info.value.status == 503 and info.value.code == "store_unavailable"
    assert "Retry-After" in info.value.headers
    assert time.monotonic() - start < 30


def test_settings_build_the_store(s3_endpoint, monkeypatch):
    from service.config import Settings
    from service.state import open_store

    monkeypatch.setenv("PIANO_SERVE_S3_SECRET_ACCESS_KEY", "testing-secret")
    settings = Settings(
        _env_file=None,
        store_backend="s3",
        s3_bucket="piano-settings-test",
        s3_endpoint_url=s3_endpoint,
        s3_region="us-east-1",
        s3_access_key_id="testing-key",
        s3_create_bucket=True,
        s3_prefix="tenant-a",
        store_ttl_s=120,
    )
    assert "testing-secret" not in repr(settings)  # credentials are SecretStr
    store = open_store(settings)
    assert isinstance(store, S3Store) and store.prefix == "tenant-a/" and store.ttl_s == 120
    rid = new_result_id()
    store.create(rid)
    assert keys(store) == [f"tenant-a/{rid}/{MARKER}"]
    with pytest.raises(ValueError, match="s3_bucket"):
        open_store(Settings(_env_file=None, store_backend="s3"))


# -- two service instances sharing the bucket, over real HTTP ---------------------------------------------------


def test_result_posted_through_one_instance_is_fetched_through_another(s3_endpoint, tmp_path: Path):
    bucket = "piano-shared"
    env = s3_settings_env(s3_endpoint, bucket)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = start_server(tmp_path / "a", env)
    try:
        second = start_server(tmp_path / "b", env)
        try:
            with first.client() as a, second.client() as b:
                theta = [[0.1, -0.05, 0.02]] * 20
                posted = a.post("/v1/layer", json={"beta": [0.5] + [0.0] * 9, "theta": theta, "side": "left"})
                assert posted.status_code == 200, posted.text
                doc = posted.json()
                rid = doc["id"]
                fetched = b.get(f"/v1/results/{rid}")
                assert fetched.status_code == 200, fetched.text
                assert fetched.json()["hands"][0]["joints"] == doc["hands"][0]["joints"]
                mesh = b.get(doc["hands"][0]["mesh_url"])  # made by the second instance, cached in the bucket
                assert mesh.status_code == 200 and mesh.content[:4] == b"glTF"
                assert a.get(doc["hands"][0]["mesh_url"]).content == mesh.content
                assert b.delete(f"/v1/results/{rid}").status_code == 204
                gone = a.get(f"/v1/results/{rid}")
                assert gone.status_code == 404 and gone.json()["error"] == "not_found"
            # Nothing went to the instances' local result directories.
            for server in (first, second):
                assert not server.store_dir.exists() or not any(server.store_dir.iterdir())
        finally:
            second.stop()
    finally:
        first.stop()
