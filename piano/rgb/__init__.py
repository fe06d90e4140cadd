"""The photo pipeline: an RGB photo in, PIANO hands fitted to it out (numpy + onnxruntime).

Modules, in the order the data flows:

- :mod:`piano.rgb.detect`: palm detection and the 21 2D hand landmarks (MediaPipe's models, converted to ONNX);
- :mod:`piano.rgb.body`: hand proposals from a person's arms (MediaPipe Holistic's pose and re-crop models);
- :mod:`piano.rgb.lift`: the 2D landmarks lifted to 3D joints (the learned lift);
- :mod:`piano.rgb.keypoint_map`: MediaPipe's 21 landmarks against PIANO's 25 joints;
- :mod:`piano.rgb.fit`: PIANO fitted to the lifted joints and the landmarks (camera frame);
- :mod:`piano.rgb.camera` and :mod:`piano.rgb.render`: the pinhole camera and the overlay and label images;
- :mod:`piano.rgb.pipeline`: all of it in one call, :func:`predict`, and the files of ``piano rgb``
  (:mod:`piano.rgb.cli`).

The names below are the pipeline's public API (``from piano import rgb; rgb.predict(...)``).
"""

from piano.rgb.pipeline import (
    RgbContext,
    RgbModels,
    detect_hands,
    draw_overlay,
    label_image,
    load_models,
    predict,
    process_photo,
    read_photo,
    refit,
    result_to_json,
)

__all__ = [
    "RgbContext",
    "RgbModels",
    "detect_hands",
    "draw_overlay",
    "label_image",
    "load_models",
    "predict",
    "process_photo",
    "read_photo",
    "refit",
    "result_to_json",
]
