"""An independent hand MRI generator for evaluation only: never used to train or tune any model.

    from model_export.evalsynth import generate_scan
    s = generate_scan(9_000_000)   # s.volume (int16 + affine), s.labels, s.joints_world, s.side, s.meta, ...

It shares nothing with the training generator (:mod:`model_export.synth`) but the PIANO library: its own
pose rule (:mod:`.pose`), a soft-tissue envelope defined by the distance from the bones with its own tissue
classes (:mod:`.envelope`, :mod:`.structures`), its own intensity rules for T1, PD, T2 and fat-suppressed
contrasts (:mod:`.contrast`) and its own scanner model (:mod:`.scanner`). ``python -m model_export.mri.evaluate``
reports it as the "independent" set; keeping it out of training is what makes that set a test of how the
pipeline holds on scans unlike its training data (``tests/model_export/test_evalsynth.py`` checks that no
training module imports it).
"""

from model_export.evalsynth.generate import VERSION, EvalScan, generate_scan

__all__ = ["VERSION", "EvalScan", "generate_scan"]
