"""Memory admission for MRI jobs: each job's peak is estimated before its volume is decompressed, and the jobs
in progress together may hold at most ``memory_budget_bytes``.

The estimate is what a volume costs from decoding to the stored result, measured on this pipeline
(``benchmarks/bench_hostile.py`` checks the bound it gives): the decompressed file and the array read from it
(``2 x`` the stored bytes per voxel), the finiteness check's masks and the label volume (about ``6`` bytes per
voxel), plus a fixed part for inference. A job whose estimate exceeds the whole budget can never run (413
``volume_too_large``); one that does not fit beside the jobs in progress is turned away for now (503
``queue_full`` with ``Retry-After``).
"""

from __future__ import annotations

import threading

from service.errors import ServiceError

MiB = 1024 * 1024
FIXED_BYTES = 64 * MiB  # inference buffers, the encoder's input grid, the result's blobs
WORK_BYTES_PER_VOXEL = 6  # finiteness masks, label volume, preview slice


def volume_job_bytes(voxels: int, stored_bytes_per_voxel: int) -> int:
    """Estimated peak bytes of an MRI job on a volume of ``voxels`` stored with that many bytes each."""
    return voxels * (2 * stored_bytes_per_voxel + WORK_BYTES_PER_VOXEL) + FIXED_BYTES


def dicom_job_bytes(uncompressed_bytes: int) -> int:
    """Estimated peak bytes of an MRI job on a DICOM zip whose entries hold ``uncompressed_bytes``: the entries
    are read into memory, their 16-bit pixels (about half a byte count per voxel) become a float32 volume."""
    return uncompressed_bytes + volume_job_bytes(uncompressed_bytes // 2, 4)


class MemoryBudget:
    """Bytes reserved by the jobs in progress, at most ``limit_bytes`` together."""

    def __init__(self, limit_bytes: int, retry_after_s: int) -> None:
        self.limit_bytes = limit_bytes
        self.retry_after_s = retry_after_s
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    @property
    def held_bytes(self) -> int:
        with self._lock:
            return sum(self._held.values())

    def reserve(self, owner: str, n: int) -> None:
        """Add ``n`` bytes to ``owner``'s reservation (released by :meth:`release`).

        Raises:
            ServiceError: 413 ``volume_too_large`` (never fits), 503 ``queue_full`` (does not fit now).
        """
        mib = -(-n // MiB)
        if n > self.limit_bytes:
            raise ServiceError(
                413,
                "volume_too_large",
                f"processing this volume needs about {mib} MiB, more than this service allows "
                f"({self.limit_bytes // MiB} MiB); send a smaller or cropped volume, or one stored as 16-bit integers",
            )
        with self._lock:
            held = sum(self._held.values())
            if held + n > self.limit_bytes:
                raise ServiceError(
                    503,
                    "queue_full",
                    f"not enough memory free for this volume now (needs about {mib} MiB); retry later",
                    headers={"Retry-After": str(self.retry_after_s)},
                )
            self._held[owner] = self._held.get(owner, 0) + n

    def release(self, owner: str) -> None:
        """Give back everything ``owner`` reserved (nothing happens if it holds nothing)."""
        with self._lock:
            self._held.pop(owner, None)
