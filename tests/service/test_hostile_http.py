"""Hostile and unusual input over real HTTP, each on a server configured for it: memory admission, crash recovery,
store cap and TTL semantics, identifiers in logs, 16-bit photos, method errors, metrics access."""

from __future__ import annotations

import httpx
import pytest

from tests.service import inputs
from tests.service.conftest import start_server
from tests.service.test_dicom_io import _right_handed_sample
from tests.service.test_uploads_http import assert_clean, expect_error, post_file

MiB = 1024 * 1024


def mri_available(server) -> bool:
    return "mri" not in httpx.get(f"{server.url}/readyz", timeout=10).json()["models"]["unavailable"]


@pytest.fixture(scope="module")
def tight_memory(tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("memory"), {"PIANO_SERVE_MEMORY_BUDGET_BYTES": str(96 * MiB)})
    yield srv
    srv.stop()


def test_memory_admission_refuses_what_cannot_fit(tight_memory):
    """A 256x256x64 int16 volume needs more than a 96 MiB budget: 413 before it is processed; a hand MRI of a
    fifth of the voxels is still served."""
    with tight_memory.client() as http:
        big = inputs.nifti_bytes(inputs.small_volume((256, 256, 64)))
        expect_error(post_file(http, "/v1/mri", big, "big.nii.gz"), 413, "volume_too_large")
        assert_clean(tight_memory, http)
        if mri_available(tight_memory):
            hand = _right_handed_sample().to_nifti_bytes(compress=True)
            response = post_file(http, "/v1/mri", hand, "hand.nii.gz")
            assert response.status_code == 200, response.text[:300]
