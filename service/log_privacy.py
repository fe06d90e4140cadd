"""Keep identifiers out of the service's log: no DICOM UIDs, whatever library writes the line.

docs/service.md promises that logs name routes and status codes only. Our own lines keep to that; libraries do not
(highdicom logs each SOP Instance UID it creates or references at INFO). So highdicom and pydicom log at WARNING
or above, and every line through the root handlers has DICOM UIDs (dotted numbers of five or more parts) replaced.
"""

from __future__ import annotations

import logging
import re

_UID = re.compile(r"(?<![\w.])\d+(?:\.\d+){4,}(?![\w.])")
REDACTED = "<uid>"
CHATTY_LIBRARIES = ("highdicom", "pydicom")


class RedactUids(logging.Filter):
    """Replaces DICOM UIDs in a record's message by ``<uid>`` (the record is formatted first)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        redacted = _UID.sub(REDACTED, message)
        if redacted != message:
            record.msg, record.args = redacted, None
        if record.exc_info and not record.exc_text:  # tracebacks can quote UIDs too
            record.exc_text = _UID.sub(REDACTED, logging.Formatter().formatException(record.exc_info))
        return True


def keep_identifiers_out_of_logs(level: int) -> None:
    """Quiet the libraries that log identifiers and redact UIDs on every root handler (call after logging is
    configured)."""
    for name in CHATTY_LIBRARIES:
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RedactUids) for f in handler.filters):
            handler.addFilter(RedactUids())
