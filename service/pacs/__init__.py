"""``piano-pacs``: a bridge between a PACS and the piano-serve HTTP API.

Two modes, one state machine (:mod:`service.pacs.state`, SQLite, so a series is processed once and retries
survive restarts of the PACS or of the bridge):

* ``dicomweb`` (:mod:`service.pacs.dicomweb`): QIDO-RS polling for MR series matching configurable filters,
  WADO-RS to fetch a series once its instance count is stable, ``POST /v1/mri`` with the series as a zip,
  ``GET`` the DICOM SEG and joints SR of each hand found (``send_sr``), STOW-RS them back to the PACS.
* ``dimse`` (:mod:`service.pacs.dimse`): a pynetdicom C-STORE SCP that collects each series until no new
  instance has arrived for a while, then runs it through the service and C-STOREs the SEG and SR to a
  configured AE.

Logs name series by a short hash of their UID and never contain patient data (names, ids, dates) or DICOM
header text; errors from the service are recorded by HTTP status and error code only.
"""
