"""UIDs never reach the log: chatty libraries quietened, dotted UIDs redacted on the root handlers."""

from __future__ import annotations

import io
import logging

from service.log_privacy import keep_identifiers_out_of_logs


def test_uids_are_redacted_and_highdicom_info_is_dropped():
    root = logging.getLogger()
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    root.addHandler(handler)
    old_level, old_hd = root.level, logging.getLogger("highdicom").level
    try:
        root.setLevel(logging.INFO)
        keep_identifiers_out_of_logs(logging.INFO)
        logging.getLogger("highdicom.seg").info("created SOP instance %s", "1.2.826.0.1.3680043.8.498.1234")
        logging.getLogger("piano_serve").warning("series %s from 127.0.0.1 (v0.28.2)", "2.25.1234567.89.1.2")
        try:
            raise ValueError("bad frame of reference 1.3.6.1.4.1.9590.100.1.2.3")
        except ValueError:
            logging.getLogger("piano_serve").exception("failed")
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        logging.getLogger("highdicom").setLevel(old_hd)
    text = stream.getvalue()
    assert "created SOP instance" not in text
    assert "series <uid> from 127.0.0.1 (v0.28.2)" in text
    assert "ValueError: bad frame of reference <uid>" in text and "9590" not in text
