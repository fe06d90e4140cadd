# A PACS demo: Orthanc (with DICOMweb) + piano-serve + the piano-pacs bridge.
#
#   docker compose -f docker/compose.yaml up --build
#
# Put the official PIANO model file in docker/piano_model/ first (PIANO_RIGHT_dict.pkl, from
# https://github.com/reyuwei/PIANO_model; it is mounted, never built into the image). Then upload an MR series
# to Orthanc (http://127.0.0.1:8042, e.g. with its web UI): the bridge finds it by QIDO-RS, sends it to
# piano-serve and stores each hand's DICOM SEG and joints SR back into the same study.
name: piano-demo
services:
  orthanc:
    image: jodogne/orthanc-plugins:1.12.4
    command: /etc/orthanc --verbose
    volumes:
      - ./orthanc.json:/etc/orthanc/orthanc.json:ro
      - orthanc-db:/var/lib/orthanc/db
    ports:
      - "8042:8042"  # web UI, REST and DICOMweb
      - "4242:4242"  # DICOM
  piano-serve:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: piano-serve
    volumes:
      - ./piano_model:/models:ro
      - piano-results:/var/lib/piano
    ports:
      - "8000:8000"
  piano-pacs:
    image: piano-serve
    command: piano-pacs
    depends_on:
      - orthanc
      - piano-serve
    environment:
      PIANO_PACS_MODE: dicomweb
      PIANO_PACS_SERVICE_URL: http://piano-serve:8000
      PIANO_PACS_DICOMWEB_URL: http://orthanc:8042/dicom-web
      PIANO_PACS_QIDO_FILTERS: '{"Modality": "MR"}'
      PIANO_PACS_STATE_DB: /var/lib/piano/pacs/state.sqlite3
      PIANO_PACS_POLL_INTERVAL_S: "15"
      PIANO_PACS_SERIES_STABLE_S: "20"
    volumes:
      - piano-pacs:/var/lib/piano
volumes:
  orthanc-db:
  piano-results:
  piano-pacs:
