"""An S3-compatible result store, shared by every replica and node of a scaled-out service.

Same interface and names as :class:`service.storage.store.LocalDiskStore`: a result is a set of blobs stored as objects
``{prefix}{id}/{name}``, plus a marker ``{prefix}{id}/.meta`` written by :meth:`S3Store.create` (blob names
cannot start with a dot, so the marker never clashes). Any S3-compatible server works (AWS S3, MinIO, Ceph
RGW, SeaweedFS, moto); a result posted through one node is fetched through any other.

Expiry, three ways, because object stores have no cheap "list with metadata":
- every object carries its result's expiry time as user metadata (``x-amz-meta-expires``); a read that finds
  it passed deletes the result and answers "not there" (lazy expiry, exact to the second);
- :meth:`S3Store.sweep` (at start-up and every few minutes) lists the prefix and deletes results whose marker
  is older than the TTL, then, oldest first, results beyond the size cap;
- optionally (``s3_lifecycle``), a bucket lifecycle rule on the prefix deletes objects a day after the TTL as a
  backstop should every replica be down for a long time (S3 lifecycle has day granularity).

The size cap is enforced against the total listed by the last sweep plus what this process wrote since: other
replicas' writes are counted at their next sweep, so across a cluster the cap holds to within one sweep period.
Ids are made by the service (:func:`service.storage.store.new_result_id`, 128 random bits); this module only
checks them.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from service.errors import ServiceError
from service.storage.store import FINAL_BLOBS, NAME_PATTERN, ResultStore, valid_id

if TYPE_CHECKING:
    from service.config import Settings

log = logging.getLogger("piano_serve")

MARKER = ".meta"
LIFECYCLE_RULE_ID = "piano-serve-result-expiry"
_EXPIRY_CACHE = 4096  # result ids whose expiry this process remembers (saves a HEAD per blob written)
_NOT_FOUND = {"404", "NoSuchKey", "NotFound", "NoSuchBucket"}


def _unavailable(exc: Exception) -> ServiceError:
    # The message names neither the key nor the endpoint's answer in full: keys hold result ids.
    return ServiceError(
        503,
        "store_unavailable",
        f"the result store cannot be reached ({type(exc).__name__}); retry later",
        headers={"Retry-After": "1"},
    )


class S3Store(ResultStore):
    """Results in an S3 bucket under ``prefix``; see the module docstring for expiry and the size cap.

    Args:
        bucket: the bucket (must exist unless ``create_bucket``).
        ttl_s: seconds a result lives after :meth:`create`.
        max_bytes: size cap over all results under ``prefix``.
        prefix: key prefix (several services may share a bucket under different prefixes).
        endpoint_url: an S3-compatible server; None for AWS. Set, it switches to path-style addressing, which
            every S3-compatible server understands.
        region: the bucket's region (None: boto3's default chain).
        access_key_id, secret_access_key: static credentials; None uses boto3's default chain (environment,
            config files, instance profile or Kubernetes service-account role).
        create_bucket: create the bucket if it is missing (development and tests).
        lifecycle: install the backstop lifecycle rule on the prefix (merged with the bucket's other rules).
        max_connections: HTTP connection pool size (the service's worker and job threads share one client).
        client: a ready boto3 S3 client (overrides the connection arguments).
    """

    def __init__(
        self,
        bucket: str,
        *,
        ttl_s: float,
        max_bytes: int,
        prefix: str = "piano-results/",
        endpoint_url: str | None = None,
        region: str | None = None,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        create_bucket: bool = False,
        lifecycle: bool = False,
        max_connections: int = 32,
        client: Any = None,
    ) -> None:
        if prefix and not prefix.endswith("/"):
            prefix += "/"
        self.bucket = bucket
        self.prefix = prefix
        self.ttl_s = ttl_s
        self.max_bytes = max_bytes
        self.client = (
            client
            if client is not None
            else self._make_client(endpoint_url, region, access_key_id, secret_access_key, max_connections)
        )
        self._lock = threading.Lock()
        self._expiry: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._listed_bytes = 0  # total under the prefix at the last sweep
        self._written_bytes = 0  # written by this process since
        if create_bucket:
            self._ensure_bucket(region)
        if lifecycle:
            self.install_lifecycle_rule()

    @classmethod
    def from_settings(cls, settings: Settings) -> S3Store:
        """The store the service's ``PIANO_SERVE_S3_*`` settings describe."""
        if not settings.s3_bucket:
            raise ValueError("store_backend=s3 needs s3_bucket (PIANO_SERVE_S3_BUCKET)")

        def secret(value: Any) -> str | None:
            return value.get_secret_value() if value is not None else None

        return cls(
            settings.s3_bucket,
            ttl_s=settings.store_ttl_s,
            max_bytes=settings.store_max_bytes,
            prefix=settings.s3_prefix,
            endpoint_url=settings.s3_endpoint_url,
            region=settings.s3_region,
            access_key_id=secret(settings.s3_access_key_id),
            secret_access_key=secret(settings.s3_secret_access_key),
            create_bucket=settings.s3_create_bucket,
            lifecycle=settings.s3_lifecycle,
            max_connections=max(10, settings.worker_threads + sum(map(settings.route_concurrency, ("mri", "rgb"))) + 4),
        )

    @staticmethod
    def _make_client(endpoint_url, region, access_key_id, secret_access_key, max_connections: int) -> Any:
        import boto3
        from botocore.config import Config

        config = Config(
            connect_timeout=5,
            read_timeout=60,
            retries={"max_attempts": 4, "mode": "standard"},
            max_pool_connections=max_connections,
            s3={"addressing_style": "path" if endpoint_url else "auto"},
        )
        session = boto3.session.Session()
        return session.client(
            "s3",
            endpoint_url=endpoint_url,
            region_name=region,
            aws_access_key_id=access_key_id,
            aws_secret_access_key=secret_access_key,
            config=config,
        )

    # -- bucket set-up ---------------------------------------------------------------------------------------

    def _ensure_bucket(self, region: str | None) -> None:
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
            return
        except ClientError as exc:
            if _code(exc) not in _NOT_FOUND:
                raise
        kwargs: dict[str, Any] = {"Bucket": self.bucket}
        if region and region != "us-east-1":
            kwargs["CreateBucketConfiguration"] = {"LocationConstraint": region}
        try:
            self.client.create_bucket(**kwargs)
        except ClientError as exc:
            if _code(exc) not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                raise
        log.info("created result bucket %s", self.bucket)

    def lifecycle_days(self) -> int:
        """Days after which the lifecycle backstop deletes an object (the TTL rounded up, plus one)."""
        return math.ceil(self.ttl_s / 86400.0) + 1

    def install_lifecycle_rule(self) -> None:
        """Add (or replace) this service's expiry rule on the prefix, keeping the bucket's other rules."""
        from botocore.exceptions import ClientError

        try:
            rules = self.client.get_bucket_lifecycle_configuration(Bucket=self.bucket).get("Rules", [])
        except ClientError as exc:
            if _code(exc) != "NoSuchLifecycleConfiguration":
                raise
            rules = []
        rule_id = f"{LIFECYCLE_RULE_ID}:{self.prefix}"
        rules = [r for r in rules if r.get("ID") != rule_id]
        rules.append(
            {
                "ID": rule_id,
                "Filter": {"Prefix": self.prefix},
                "Status": "Enabled",
                "Expiration": {"Days": self.lifecycle_days()},
            }
        )
        self.client.put_bucket_lifecycle_configuration(Bucket=self.bucket, LifecycleConfiguration={"Rules": rules})

    # -- keys and expiry -------------------------------------------------------------------------------------

    def _key(self, result_id: str, name: str) -> str:
        return f"{self.prefix}{result_id}/{name}"

    def _remember(self, result_id: str, expires: float) -> None:
        with self._lock:
            self._expiry[result_id] = expires
            self._expiry.move_to_end(result_id)
            while len(self._expiry) > _EXPIRY_CACHE:
                self._expiry.popitem(last=False)

    def _forget(self, result_id: str) -> None:
        with self._lock:
            self._expiry.pop(result_id, None)

    def _expires(self, result_id: str, *, cached: bool) -> float | None:
        """The result's expiry time from the marker's metadata (or, with ``cached``, from what this process
        remembers: writers skip a HEAD per blob); None if there is no such result."""
        if cached:
            with self._lock:
                remembered = self._expiry.get(result_id)
            if remembered is not None:
                return remembered
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self._key(result_id, MARKER))
        except ClientError as exc:
            if _code(exc) in _NOT_FOUND:
                return None
            raise _unavailable(exc) from exc
        except BotoCoreError as exc:
            raise _unavailable(exc) from exc
        expires = _meta_expires(head.get("Metadata", {}))
        if expires is None:  # a marker written by something else: go by its age
            expires = head["LastModified"].timestamp() + self.ttl_s
        self._remember(result_id, expires)
        return expires

    def _live_expiry(self, result_id: str, *, cached: bool) -> float | None:
        """The expiry of a live result; an expired one is deleted on the spot (lazy expiry)."""
        expires = self._expires(result_id, cached=cached)
        if expires is not None and expires < time.time():
            self.delete(result_id)
            return None
        return expires

    # -- ResultStore -----------------------------------------------------------------------------------------

    def create(self, result_id: str) -> float:
        if not valid_id(result_id):
            raise KeyError(result_id)
        now = time.time()
        expires = now + self.ttl_s
        body = json.dumps({"created": now, "expires": expires}).encode()
        self._put_object(self._key(result_id, MARKER), body, expires)
        self._remember(result_id, expires)
        self._count_written(len(body))
        return expires

    def put(self, result_id: str, name: str, data: bytes) -> None:
        if not NAME_PATTERN.match(name):
            raise ValueError(f"invalid blob name {name!r}")
        if not valid_id(result_id):
            raise KeyError(result_id)
        expires = self._live_expiry(result_id, cached=True)
        if expires is None:
            raise KeyError(result_id)
        self._put_object(self._key(result_id, name), data, expires)
        if self._count_written(len(data)):
            # Evict to a bit under the cap: each sweep lists the whole prefix, so keep them rare under load.
            self.sweep(keep=result_id, target_bytes=int(self.max_bytes * 0.9))

    def get(self, result_id: str, name: str) -> bytes | None:
        if not (valid_id(result_id) and NAME_PATTERN.match(name)):
            return None
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            obj = self.client.get_object(Bucket=self.bucket, Key=self._key(result_id, name))
            data = obj["Body"].read()
        except ClientError as exc:
            if _code(exc) in _NOT_FOUND:
                return None
            raise _unavailable(exc) from exc
        except BotoCoreError as exc:
            raise _unavailable(exc) from exc
        expires = _meta_expires(obj.get("Metadata", {}))
        if expires is not None and expires < time.time():
            self.delete(result_id)
            return None
        return data

    def exists(self, result_id: str) -> bool:
        if not valid_id(result_id):
            return False
        return self._live_expiry(result_id, cached=False) is not None  # another replica may have deleted it

    def delete(self, result_id: str) -> bool:
        if not valid_id(result_id):
            return False
        self._forget(result_id)
        keys = [item["Key"] for item in self._list(f"{self.prefix}{result_id}/")]
        self._delete_keys(keys)
        return bool(keys)

    def sweep(self, keep: str | None = None, target_bytes: int | None = None) -> int:
        """Delete expired results, then the oldest finished ones until at most ``target_bytes`` (default: the
        cap) remain; returns how many went. ``keep`` and every result without its final document (still being
        written) are never evicted for size."""
        now = time.time()
        target = self.max_bytes if target_bytes is None else target_bytes
        groups: dict[str, dict[str, Any]] = {}
        for item in self._list(self.prefix):
            result_id, _, name = item["Key"][len(self.prefix) :].partition("/")
            if not valid_id(result_id):
                continue  # not ours (another tool's objects under the prefix)
            group = groups.setdefault(
                result_id, {"keys": [], "size": 0, "created": math.inf, "marker": None, "final": False}
            )
            group["keys"].append(item["Key"])
            group["size"] += int(item.get("Size", 0))
            modified = item["LastModified"].timestamp()
            group["created"] = min(group["created"], modified)
            if name == MARKER:
                group["marker"] = modified
            elif name in FINAL_BLOBS:
                group["final"] = True
        doomed: list[str] = []
        total = 0
        for result_id, group in groups.items():
            created = group["marker"] if group["marker"] is not None else group["created"]
            group["created"] = created
            if result_id != keep and created + self.ttl_s < now:
                doomed.append(result_id)
            else:
                total += group["size"]
        for result_id, group in sorted(groups.items(), key=lambda kv: kv[1]["created"]):
            if total <= target:
                break
            # A result still being written (by this or another replica: no final document yet) is never
            # evicted for size; expiry still applies, so a writer that died leaves it only until the TTL.
            if result_id in doomed or result_id == keep or not group["final"]:
                continue
            doomed.append(result_id)
            total -= group["size"]
        for result_id in doomed:
            self._forget(result_id)
        self._delete_keys([key for result_id in doomed for key in groups[result_id]["keys"]])
        with self._lock:
            self._listed_bytes = total
            self._written_bytes = 0
        return len(doomed)

    @property
    def total_bytes(self) -> int:
        """Bytes under the prefix as of the last sweep plus what this process wrote since (an upper bound)."""
        with self._lock:
            return self._listed_bytes + self._written_bytes

    # -- S3 calls --------------------------------------------------------------------------------------------

    def _count_written(self, n: int) -> bool:
        """Count bytes written; True when the estimate passes the cap (time to sweep)."""
        with self._lock:
            self._written_bytes += n
            return self._listed_bytes + self._written_bytes > self.max_bytes

    def _put_object(self, key: str, data: bytes, expires: float) -> None:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            self.client.put_object(Bucket=self.bucket, Key=key, Body=data, Metadata={"expires": f"{expires:.3f}"})
        except (ClientError, BotoCoreError) as exc:
            raise _unavailable(exc) from exc

    def _list(self, prefix: str) -> Iterator[dict[str, Any]]:
        from botocore.exceptions import BotoCoreError, ClientError

        paginator = self.client.get_paginator("list_objects_v2")
        try:
            for page in paginator.paginate(Bucket=self.bucket, Prefix=prefix):
                yield from page.get("Contents", [])
        except (ClientError, BotoCoreError) as exc:
            raise _unavailable(exc) from exc

    def _delete_keys(self, keys: list[str]) -> None:
        from botocore.exceptions import BotoCoreError, ClientError

        for start in range(0, len(keys), 1000):  # DeleteObjects takes at most 1000 keys
            chunk = keys[start : start + 1000]
            try:
                self.client.delete_objects(
                    Bucket=self.bucket, Delete={"Objects": [{"Key": k} for k in chunk], "Quiet": True}
                )
            except (ClientError, BotoCoreError) as exc:
                raise _unavailable(exc) from exc


def _code(exc: Exception) -> str:
    return str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))


def _meta_expires(metadata: dict[str, str]) -> float | None:
    try:
        return float(metadata["expires"])
    except (KeyError, TypeError, ValueError):
        return None
