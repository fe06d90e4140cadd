"""Decoding with limits: NIfTI headers checked before the data, bounded gzip, zip safety, image pixel bombs."""

from __future__ import annotations

import gzip
import time

import numpy as np
import pytest

from piano.errors import PianoError
from service.config import Settings
from service.decode import decode_image, decode_volume, sniff
from service.errors import ServiceError, from_piano_error
from tests.service import inputs


@pytest.fixture()
def settings(tmp_path) -> Settings:
    return Settings(
        store_dir=tmp_path / "results",
        max_voxels=512 * 512 * 256,
        max_decompressed_bytes=96 * 1024 * 1024,
        max_image_pixels=4_000_000,
        _env_file=None,
    )


def write(tmp_path, data: bytes, name: str = "upload.bin"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def status_of(exc: BaseException) -> tuple[int, str]:
    error = from_piano_error(exc) if isinstance(exc, PianoError) else exc
    assert isinstance(error, ServiceError), exc
    return error.status, error.code


def refused(path, settings, decoder=decode_volume) -> tuple[int, str]:
    with pytest.raises((ServiceError, PianoError)) as info:
        decoder(path, settings)
    return status_of(info.value)


def test_nifti_round_trip_plain_and_gzip(tmp_path, settings):
    data = inputs.small_volume()
    affine = np.array([[0.0, 0.0, 1.5, -10.0], [0.8, 0.0, 0.0, 20.0], [0.0, 0.8, 0.0, 5.0], [0, 0, 0, 1]])
    for compress in (True, False):
        decoded = decode_volume(write(tmp_path, inputs.nifti_bytes(data, affine, compress=compress)), settings)
        assert np.array_equal(decoded.volume.data, data)
        assert np.allclose(decoded.volume.affine, affine)
        assert decoded.source_format == ("nifti_gz" if compress else "nifti")


def test_sniff_by_magic_bytes():
    assert sniff(inputs.nifti_bytes(inputs.small_volume(), compress=False)) == "nifti1"
    assert sniff(b"\x1f\x8b" + bytes(400)) == "gzip"
    assert sniff(inputs.png_image()) == "png"
    assert sniff(b"hello world" * 50) == "unknown"


def _zero_middle(raw: bytes) -> bytes:
    """A .nii.gz whose deflate stream is zeroed between its first and last 40 bytes (invalid blocks)."""
    return raw[:40] + bytes(len(raw) - 80) + raw[-40:]


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda: b"", (400, "empty_file")),
        (lambda: inputs.nifti_bytes(inputs.small_volume())[:300], (400, "truncated_input")),
        (lambda: inputs.nifti_bytes(inputs.small_volume())[:-40], (400, "truncated_input")),
        (lambda: _zero_middle(inputs.nifti_bytes(inputs.small_volume())), (400, "truncated_input")),
        (lambda: inputs.nifti_bytes(inputs.small_volume(), compress=False)[:-100], (400, "truncated_input")),
        (lambda: b"GIF89a" + bytes(600), (415, "unsupported_format")),
        (lambda: inputs.png_image(), (415, "unsupported_format")),
        (lambda: inputs.nifti_bytes(np.zeros((16, 16), np.int16)), (422, "not_3d")),
        (lambda: inputs.nifti_bytes(np.zeros((8, 8, 8, 3), np.int16)), (422, "not_3d")),
        (
            lambda: inputs.with_dims(inputs.nifti_bytes(inputs.small_volume(), compress=False), (30000, 30000, 30000)),
            (413, "too_many_voxels"),
        ),
        (
            lambda: inputs.with_dims(inputs.nifti_bytes(inputs.small_volume(), compress=False), (0, 5, 5)),
            (400, "bad_header"),
        ),
        (lambda: inputs.gzip_of_zeros(64), (415, "unsupported_format")),
    ],
    ids=[
        "empty",
        "gz-cut-in-header",
        "gz-cut-in-data",
        "gz-corrupt-deflate",
        "nii-cut",
        "gif",
        "png",
        "2d",
        "4d",
        "absurd-dims",
        "zero-dim",
        "gzip-zeros",
    ],
)
def test_bad_volumes_are_refused(tmp_path, settings, make, expected):
    assert refused(write(tmp_path, make()), settings) == expected


def test_four_d_with_one_volume_is_fine(tmp_path, settings):
    data = inputs.small_volume()[..., None]
    decoded = decode_volume(write(tmp_path, inputs.nifti_bytes(data)), settings)
    assert decoded.volume.shape == data.shape[:3]


def test_nan_and_inf_voxels(tmp_path, settings):
    for bad in (np.nan, np.inf):
        data = np.ones((8, 8, 8), np.float32)
        data[3, 4, 5] = bad
        assert refused(write(tmp_path, inputs.nifti_bytes(data)), settings) == (422, "non_finite_voxels")


def test_gzip_bomb_stops_early(tmp_path, settings):
    bomb = inputs.gzip_bomb_nifti()
    assert len(bomb) < 2 * 1024 * 1024  # 256 MiB behind a 2000^3 header in well under 2 MiB
    start = time.perf_counter()
    assert refused(write(tmp_path, bomb), settings) == (413, "too_many_voxels")
    assert time.perf_counter() - start < 1.0
    # Within the voxel limit but over the decompressed-size limit.
    big = inputs.gzip_bomb_nifti(dims=(250, 250, 250))
    tight = settings.model_copy(update={"max_decompressed_bytes": 8 * 1024 * 1024})
    assert refused(write(tmp_path, big), tight) == (413, "decompressed_too_large")


MiB = 1024 * 1024


def default_limits(tmp_path) -> Settings:
    """The shipped limits (2 GiB decompressed, 512^3 voxels, 200x compression, 2 GiB memory budget)."""
    return Settings(store_dir=tmp_path / "results", _env_file=None)


def refused_within(path, settings, reserve=None, max_alloc=64 * MiB) -> tuple[int, str]:
    """The refusal of ``path``, after checking that decoding allocated at most ``max_alloc`` bytes on the way."""
    import tracemalloc

    tracemalloc.start()
    try:
        with pytest.raises((ServiceError, PianoError)) as info:
            decode_volume(path, settings, **({} if reserve is None else {"reserve": reserve}))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < max_alloc, f"decoding allocated {peak >> 20} MiB before refusing"
    return status_of(info.value)


def test_gzip_bombs_within_the_size_limits_stop_early(tmp_path):
    """Headers that pass the voxel and size limits (512^3 int16 and float64 in under 1 MiB): the file is too small
    for the data it announces at the ratio limit, so it is refused from its header, before it takes any memory from
    the budget; a stream that lies about its length is stopped by the ratio after a few MiB of output."""
    from service.runtime.memory import MemoryBudget

    settings = default_limits(tmp_path)
    budget = MemoryBudget(settings.memory_budget_bytes, settings.retry_after_s)
    for dtype in (np.int16, np.float64):
        bomb = write(tmp_path, inputs.gzip_bomb_nifti((512, 512, 512), dtype, mib=64), "bomb.nii.gz")
        assert bomb.stat().st_size < 1 * MiB
        assert refused_within(bomb, settings) == (413, "decompressed_too_large")
        assert refused_within(bomb, settings, lambda n: budget.reserve("a", n)) == (413, "decompressed_too_large")
        assert budget.held_bytes == 0
    # 64 MiB of zeros, then 2 MiB of noise in the same stream: large enough for its header (256 MiB announced
    # in 2 MiB, 128x), a bomb all the same: the zeros come out a thousand times faster than they go in.
    padded = inputs.gzip_bomb_nifti((512, 512, 512), np.int16, mib=64, tail=np.random.default_rng(0).bytes(2 * MiB))
    assert 256 * MiB / 200 < len(padded) < 256 * MiB / 100
    assert refused_within(write(tmp_path, padded, "padded.nii.gz"), settings) == (413, "decompressed_too_large")


def test_memory_estimate_over_the_budget(tmp_path):
    """A 256x256x64 int16 volume of noise (not a bomb) needs about 106 MiB: refused by a 96 MiB budget."""
    from service.runtime.memory import MemoryBudget

    settings = default_limits(tmp_path)
    budget = MemoryBudget(96 * MiB, retry_after_s=1)
    path = write(tmp_path, inputs.nifti_bytes(inputs.small_volume((256, 256, 64))), "noise.nii.gz")
    assert refused_within(path, settings, lambda n: budget.reserve("a", n)) == (413, "volume_too_large")


def test_zip_of_many_small_bomb_entries(tmp_path):
    """300 entries of 1 MiB zeros (~300 KiB compressed in all): refused from the directory, nothing inflated."""
    path = write(tmp_path, inputs.zip_of_small_zero_entries(300), "many.zip")
    assert path.stat().st_size < 3 * MiB
    start = time.perf_counter()
    assert refused_within(path, default_limits(tmp_path)) == (413, "decompressed_too_large")
    assert time.perf_counter() - start < 1.0


def test_memory_budget_admits_what_fits_beside_running_jobs():
    from service.runtime.memory import MemoryBudget, volume_job_bytes

    budget = MemoryBudget(1024 * MiB, retry_after_s=3)
    need = volume_job_bytes(256 * 256 * 200, 2)  # a 256x256x200 int16 volume
    assert 64 * MiB < need < 256 * MiB
    for owner in ("a", "b", "c"):
        budget.reserve(owner, need)
    with pytest.raises(ServiceError) as info:
        budget.reserve("d", 3 * need)
    assert (info.value.status, info.value.code, info.value.headers) == (503, "queue_full", {"Retry-After": "3"})
    budget.release("a")
    budget.release("b")
    budget.reserve("d", 3 * need)
    with pytest.raises(ServiceError) as info:
        budget.reserve("e", 2048 * MiB)
    assert (info.value.status, info.value.code) == (413, "volume_too_large")


def test_zip_path_tricks_links_and_bombs(tmp_path, settings):
    for name in ("../evil.dcm", "/etc/cron.d/evil", "a/../../evil.dcm", "C:/evil.dcm", "..\\evil.dcm"):
        path = write(tmp_path, inputs.zip_with({name: b"x"}))
        assert refused(path, settings) == (400, "unsafe_zip_entry"), name
    path = write(tmp_path, inputs.zip_with({"ok.dcm": b"x"}, symlink="link.dcm"))
    assert refused(path, settings) == (400, "unsafe_zip_entry")
    path = write(tmp_path, inputs.zip_bomb(120))
    assert refused(path, settings) == (413, "decompressed_too_large")
    path = write(tmp_path, inputs.zip_with({"dir/": b""}))
    assert refused(path, settings) == (400, "empty_archive")
    path = write(tmp_path, inputs.zip_with({"a.dcm": b"x" * 1000})[:60])
    assert refused(path, settings) == (400, "truncated_input")


def test_images(tmp_path, settings):
    decoded = decode_image(write(tmp_path, inputs.png_image(64, 48)), settings)
    assert decoded.rgb.shape == (48, 64, 3) and decoded.rgb.dtype == np.uint8
    start = time.perf_counter()
    assert refused(write(tmp_path, inputs.png_bomb()), settings, decode_image) == (413, "image_too_large")
    assert time.perf_counter() - start < 1.0
    assert refused(write(tmp_path, b""), settings, decode_image) == (400, "empty_file")
    assert refused(write(tmp_path, inputs.png_image()[:60]), settings, decode_image) == (400, "truncated_input")
    nii = inputs.nifti_bytes(inputs.small_volume())
    assert refused(write(tmp_path, nii), settings, decode_image) == (415, "unsupported_format")
    assert refused(write(tmp_path, gzip.compress(b"x")), settings, decode_image) == (415, "unsupported_format")


def test_zero_voxel_size_is_a_bad_header(tmp_path, settings):
    """pixdim 0 without an sform: 400 bad_header (nibabel would read it as 1 mm); with an sform, the sform rules."""
    raw = inputs.nifti_bytes(inputs.small_volume(), compress=False)
    for pixdim in ((0.8, 0.8, 0.0), (0.0, 0.8, 1.5), (float("nan"), 0.8, 1.5)):
        bad = inputs.with_pixdim(raw, pixdim, sform=False)
        assert refused(write(tmp_path, bad, "a.nii"), settings) == (400, "bad_header"), pixdim
        assert refused(write(tmp_path, gzip.compress(bad), "a.nii.gz"), settings) == (400, "bad_header"), pixdim
    decoded = decode_volume(write(tmp_path, inputs.with_pixdim(raw, (0.8, 0.8, 0.0), sform=True), "b.nii"), settings)
    np.testing.assert_allclose(decoded.volume.spacing, [0.8, 0.8, 1.5], atol=1e-6)
