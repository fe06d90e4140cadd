"""Cheap, exact augmentations of cached training items (numpy).

The crops are not rotated: the encoder sees every crop in its principal-axes frame
(:func:`piano.mri.pipeline.canonical_crop`), where hands lie alike, and the scanner orientations of the generator
(:mod:`model_export.synth`) already vary what that frame has to absorb.

* Mirroring turns a right hand into a left one (in the principal-axes view: the second axis flipped):
  such an item only trains the "right hand" logit (its parameters would be those of a left hand, which
  PIANO cannot represent).
* Intensity: gamma and contrast jitter on the normalised crop.
"""

from __future__ import annotations

import numpy as np


def intensity_jitter(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random gamma (0.7-1.4) and contrast/offset jitter of a normalised crop."""
    gamma = float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
    out = np.clip(crop, 0.0, None) ** gamma
    return (out * rng.uniform(0.85, 1.15) + rng.uniform(-0.05, 0.05)).astype(np.float32)
