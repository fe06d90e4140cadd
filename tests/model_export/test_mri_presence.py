"""The presence-logit refit: head phantoms as negatives, the logistic read-out of frozen features."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import data, presence  # noqa: E402
from model_export.mri.net import MriEncoder  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402


def test_head_phantoms_are_deterministic_centred_heads() -> None:
    a, b = data.head_crop(np.random.default_rng(3)), data.head_crop(np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (mri.GRID,) * 3 and a.dtype == np.float32
    # A head-sized piece of tissue, its box centred on the crop as the pipeline centres its crops.
    for seed in range(6):
        tissue = np.argwhere(data.head_crop(np.random.default_rng(seed)) > 0.1)
        assert len(tissue) * mri.SPACING_MM**3 / 1000.0 > 20.0
        centre = (tissue.min(axis=0) + tissue.max(axis=0)) / 2.0
        assert np.all(np.abs(centre - (mri.GRID - 1) / 2.0) <= 1.0)


def test_logistic_read_out_separates_what_the_start_did_not() -> None:
    rng = np.random.default_rng(0)
    direction = rng.normal(size=16)
    x = rng.normal(size=(400, 16))
    y = (x @ direction > 0).astype(float)
    w0 = -direction  # a start that gets it all wrong
    assert presence.accuracy(x, y, w0, 0.0) < 0.05
    w, b = presence.fit_logistic(x, y, w0, 0.0)
    assert presence.accuracy(x, y, w, b) > 0.97


def test_features_are_the_last_hidden_layer() -> None:
    net = MriEncoder(mri.GRID, 4, 16, "fc").eval()
    views = [np.random.default_rng(k).random((mri.GRID,) * 3, dtype=np.float32) for k in range(3)]
    f = presence.features(net, views, batch=2)
    assert f.shape == (3, 16)
    with torch.no_grad():
        logits = net(torch.from_numpy(np.stack(views)[:, None]))[3].numpy()
    w, b = net.head_logits.weight.detach().numpy(), net.head_logits.bias.detach().numpy()
    np.testing.assert_allclose(f @ w.T + b, logits, atol=1e-5)


class _Views:
    """The two things refit_side asks of a Store: which items are hands, and their principal-axes views."""

    def __init__(self, n: int) -> None:
        self.views = []
        for k in range(n):
            view = np.random.default_rng(k).random((mri.GRID,) * 3, dtype=np.float32)
            view[:, : 8 + 2 * k] += 2.0  # chirality: bright on one side along the axis a mirror image flips
            self.views.append(view)

    def get(self, key: str) -> np.ndarray:
        assert key == "present"
        return np.ones(len(self.views))

    def principal(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.views[i], np.eye(3)


def test_side_read_out_is_fitted_on_crop_and_mirror_image_pairs() -> None:
    torch.manual_seed(0)
    net = MriEncoder(mri.GRID, 4, 16, "fc").eval()
    store = _Views(12)
    d = presence.view_pairs(net, store, np.arange(12))
    mirrored = [mri.mirror_view(v, np.eye(3))[0] for v in store.views]
    np.testing.assert_allclose(d, presence.features(net, mirrored) - presence.features(net, store.views), atol=1e-5)
    with torch.no_grad():
        net.head_logits.weight[1] = torch.from_numpy(d.mean(axis=0).astype(np.float32))  # a start that gets it wrong
    w, report = presence.refit_side(net, store, store, 12, np.random.default_rng(0))
    # The pipeline calls the crop a right hand when the evidence w . (f_mirror - f_crop) is negative.
    assert report["train_pairs"]["before"] < 0.5
    assert report["train_pairs"]["after"] == presence.pair_accuracy(d, w) > 0.9
