"""The PACS bridge (service.pacs) against a real Orthanc with its DICOMweb plugin, and its SQLite state.

Orthanc (Debian packages ``orthanc`` and ``orthanc-dicomweb``) is started here on loopback with a temporary
configuration and storage; series are uploaded through its REST API. The end-to-end tests also run the
real piano-serve (tests/service/conftest.py) and go as far as the service can: without a trained MRI model
the service answers 503 ``model_unavailable``, which the bridge must record as a retryable failure; the
rest of the round trip (SEG built, stored in Orthanc, read back) is checked with the same SEG builder the
service uses, on the series as fetched from Orthanc.
"""

from __future__ import annotations

import glob
import io
import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pydicom
import pytest

from piano.io.dicom import read_dicom_zip
from piano.io.dicom_seg import build_seg, labels_from_seg, part10_bytes, read_seg
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.rotations import axis_angle_to_matrix
from service.pacs.bridge import DicomWebBridge, DimseBridge
from service.pacs.client import ServiceClient, series_zip
from service.pacs.config import PacsSettings
from service.pacs.dicomweb import DicomWebClient, multipart_body, parse_multipart
from service.pacs.dimse import StoreReceiver, send_instances
from service.pacs.state import RetryPolicy, StateStore
from tests.service.conftest import free_port
from tests.service.dicom_series import encode, series_datasets, write_zip

pytestmark = pytest.mark.pacs

PLUGIN_GLOBS = (
    "/usr/share/orthanc/plugins/libOrthancDicomWeb.so*",
    "/usr/lib/orthanc/libOrthancDicomWeb.so*",
    "/usr/lib/*/orthanc/libOrthancDicomWeb.so*",
)


@dataclass
class Orthanc:
    """A running Orthanc: REST + DICOMweb at ``url``, DICOM at ``dicom_port``; ``scp_port`` is the port of
    the modality "piano" it knows (our C-STORE SCP)."""

    url: str
    dicom_port: int
    scp_port: int
    config: Path
    log: Path
    proc: subprocess.Popen | None = None

    @property
    def dicomweb(self) -> str:
        return f"{self.url}/dicom-web"

    def start(self, timeout_s: float = 30.0) -> None:
        binary = shutil.which("Orthanc") or "/usr/sbin/Orthanc"
        self.proc = subprocess.Popen(
            [binary, str(self.config)], cwd=self.config.parent, stdout=self.log.open("ab"), stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"Orthanc exited:\n{self.log.read_text(errors='replace')[-3000:]}")
            try:
                if httpx.get(f"{self.url}/system", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("Orthanc did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def upload(self, instances: list[bytes]) -> None:
        with httpx.Client(base_url=self.url, timeout=30.0) as client:
            for data in instances:
                response = client.post("/instances", content=data, headers={"Content-Type": "application/dicom"})
                assert response.status_code == 200, response.text

    def find(self, **query: str) -> list[str]:
        """Orthanc ids of the instances matching ``query`` (DICOM keywords)."""
        response = httpx.post(f"{self.url}/tools/find", json={"Level": "Instance", "Query": query}, timeout=30.0)
        response.raise_for_status()
        return response.json()

    def instance_file(self, orthanc_id: str) -> bytes:
        return httpx.get(f"{self.url}/instances/{orthanc_id}/file", timeout=30.0).content

    def series_id(self, series_uid: str) -> str:
        response = httpx.post(f"{self.url}/tools/lookup", content=series_uid, timeout=30.0)
        return next(item["ID"] for item in response.json() if item["Type"] == "Series")


def _plugin() -> str | None:
    for pattern in PLUGIN_GLOBS:
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    return None


@pytest.fixture
def orthanc(tmp_path):
    if not (shutil.which("Orthanc") or Path("/usr/sbin/Orthanc").exists()):
        pytest.skip("Orthanc is not installed (apt-get install orthanc orthanc-dicomweb)")
    plugin = _plugin()
    if plugin is None:
        pytest.skip("the Orthanc DICOMweb plugin is not installed (apt-get install orthanc-dicomweb)")
    root = tmp_path / "orthanc"
    (root / "db").mkdir(parents=True)
    http_port, dicom_port, scp_port = free_port(), free_port(), free_port()
    config = {
        "Name": "piano-test",
        "StorageDirectory": str(root / "db"),
        "IndexDirectory": str(root / "db"),
        "HttpPort": http_port,
        "DicomPort": dicom_port,
        "DicomAet": "ORTHANC",
        "RemoteAccessAllowed": False,
        "AuthenticationEnabled": False,
        "DicomCheckCalledAet": False,
        "Plugins": [plugin],
        "DicomWeb": {"Enable": True, "Root": "/dicom-web/", "EnableWado": True},
        "DicomModalities": {"piano": ["PIANO", "127.0.0.1", scp_port]},
        "StableAge": 1,
    }
    path = root / "orthanc.json"
    path.write_text(json.dumps(config, indent=1))
    server = Orthanc(f"http://127.0.0.1:{http_port}", dicom_port, scp_port, path, root / "orthanc.log")
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def hand_series(model, demo_poses):
    """A small MR series with the hand's bones bright, and the bone labels on its grid."""
    vertices = NumpyPiano(model)(demo_poses[5:6], np.zeros((1, 10))).vertices[0]
    shape = (96, 104, 40)
    affine = np.eye(4)
    affine[:3, :3] = axis_angle_to_matrix(np.array([0.2, 0.5, -0.3])) @ np.diag([1.3, 1.4, 2.6])
    affine[:3, 3] = vertices.mean(axis=0) - affine[:3, :3] @ (np.array(shape) / 2.0)
    labels = rasterize_bones(model, vertices, shape, affine)
    image = Volume(np.where(labels > 0, 900.0, 150.0), affine)
    return labels, [encode(ds) for ds in series_datasets(image)]


def _settings(tmp_path: Path, orthanc: Orthanc | None = None, **overrides) -> PacsSettings:
    values = {
        "state_db": tmp_path / "state.sqlite3",
        "incoming_dir": tmp_path / "incoming",
        "series_stable_s": 0.0,
        "backoff_base_s": 0.0,
        "max_attempts": 3,
        "service_timeout_s": 120.0,
    }
    if orthanc is not None:
        values.update(
            dicomweb_url=orthanc.dicomweb,
            destination_port=orthanc.dicom_port,
            destination_ae_title="ORTHANC",
            port=orthanc.scp_port,
        )
    return PacsSettings(**{**values, **overrides})


def _series_uid(instances: list[bytes]) -> str:
    return str(pydicom.dcmread(io.BytesIO(instances[0]), stop_before_pixels=True).SeriesInstanceUID)


# -- SQLite state -------------------------------------------------------------------------------------------


def test_state_machine_processes_once_and_survives_restarts(tmp_path):
    path = tmp_path / "state.sqlite3"
    state = StateStore(path, RetryPolicy(max_attempts=2, base_s=10.0, max_s=100.0))
    state.observe("1.2.3", "1.2", "dicomweb", 5, now=100.0)
    assert state.promote_stable(30.0, now=120.0) == 0  # not stable long enough
    state.observe("1.2.3", "1.2", "dicomweb", 6, now=125.0)  # still growing: clock restarts
    assert state.promote_stable(30.0, now=150.0) == 0
    assert state.promote_stable(30.0, now=156.0) == 1
    claimed = state.claim(now=156.0)
    assert claimed.series_uid == "1.2.3" and claimed.status == "running" and claimed.attempts == 1
    assert state.claim(now=156.0) is None
    # The bridge stops while running; on restart the series is pending again.
    state.close()
    state = StateStore(path, RetryPolicy(max_attempts=2, base_s=10.0, max_s=100.0))
    assert state.recover(now=200.0) == 1
    claimed = state.claim(now=200.0)
    assert claimed.attempts == 2
    assert state.fail("1.2.3", "service: HTTP 503", retryable=True, now=200.0) == "failed"  # attempts used up
    # A second series: retryable failure with backoff, then success.
    state.observe("9.9", "9", "dicomweb", 1, now=300.0)
    state.promote_stable(0.0, now=300.0)
    state.claim(now=300.0)
    assert state.fail("9.9", "PACS WADO-RS: ConnectError", retryable=True, now=300.0) == "pending"
    record = state.get("9.9")
    assert 309.0 <= record.next_attempt_at <= 311.0  # 10 s +- 10 %
    assert state.claim(now=305.0) is None
    assert state.claim(now=312.0).series_uid == "9.9"
    state.succeed("9.9", "abc", ["1.2.826.1"], now=313.0)
    # Reported again by the PACS: done series are never collected or processed again.
    state.observe("9.9", "9", "dicomweb", 1, now=400.0)
    assert state.add_instance("9.9", "9", "dimse", now=400.0) is False
    assert state.promote_stable(0.0, now=500.0) == 0 and state.claim(now=500.0) is None
    assert state.get("9.9").status == "done" and state.get("9.9").seg_uids == "1.2.826.1"
    # Permanent failures are final at once.
    state.observe("7.7", "7", "dicomweb", 1, now=600.0)
    state.promote_stable(0.0, now=600.0)
    state.claim(now=600.0)
    assert state.fail("7.7", "service POST /v1/mri: HTTP 422 multiple_series", retryable=False, now=600.0) == "failed"
    state.close()


def test_multipart_round_trip():
    parts = [b"\x00" * 10 + b"--not-a-boundary\r\n", b"DICM" * 100, b""]
    body, content_type = multipart_body(parts)
    assert parse_multipart(body, content_type) == parts


# -- against Orthanc ----------------------------------------------------------------------------------------


def test_dicomweb_round_trip_with_seg(orthanc, hand_series, tmp_path):
    """QIDO finds the uploaded series, WADO returns it, the SEG built on it is STOWed and reads back equal."""
    labels, instances = hand_series
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    pacs = DicomWebClient(orthanc.dicomweb)
    found = [ref for ref in pacs.search_series({"Modality": "MR"}) if ref.series_uid == series_uid]
    assert len(found) == 1 and found[0].instances == len(instances)
    fetched = pacs.retrieve_series(found[0].study_uid, series_uid)
    assert sorted(map(_sop_uids, fetched)) == sorted(map(_sop_uids, instances))
    zipped = write_zip(tmp_path / "fetched.zip", [(f"{i}.dcm", d) for i, d in enumerate(fetched)])
    volume, source = read_dicom_zip(zipped)
    seg = part10_bytes(build_seg(source, labels, side="right"))
    pacs.store([seg])
    ids = orthanc.find(Modality="SEG")
    assert len(ids) == 1
    stored = read_seg(orthanc.instance_file(ids[0]))
    assert stored.ReferencedSeriesSequence[0].SeriesInstanceUID == series_uid
    assert len(stored.SegmentSequence) == 20
    np.testing.assert_array_equal(labels_from_seg(stored, volume.shape, volume.affine), labels)
    # QIDO with the default filter does not report the SEG series: the bridge never feeds its own output back.
    assert all(ref.series_uid != stored.SeriesInstanceUID for ref in pacs.search_series({"Modality": "MR"}))
    pacs.close()


def _sop_uids(data: bytes) -> str:
    return str(pydicom.dcmread(io.BytesIO(data), stop_before_pixels=True).SOPInstanceUID)


def test_dimse_receive_from_orthanc_and_send_back(orthanc, hand_series, tmp_path):
    labels, instances = hand_series
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    state = StateStore(tmp_path / "state.sqlite3")
    receiver = StoreReceiver(tmp_path / "incoming", state, ae_title="PIANO")
    receiver.start("127.0.0.1", orthanc.scp_port)
    try:
        job = {"Resources": [orthanc.series_id(series_uid)], "Synchronous": True}
        response = httpx.post(f"{orthanc.url}/modalities/piano/store", json=job, timeout=120.0)
        assert response.status_code == 200, response.text
        record = state.get(series_uid)
        assert record.status == "collecting" and record.instances == len(instances)
        files = sorted(receiver.series_dir(series_uid).glob("*.dcm"))
        assert len(files) == len(instances)
        # No UID text in file or folder names.
        assert series_uid not in str(files[0])
        volume, source = read_dicom_zip(write_zip(tmp_path / "r.zip", [(f.name, f.read_bytes()) for f in files]))
        seg = part10_bytes(build_seg(source, labels))
        send_instances([seg], host="127.0.0.1", port=orthanc.dicom_port, ae_title="ORTHANC", calling_ae_title="PIANO")
        ids = orthanc.find(Modality="SEG")
        assert len(ids) == 1
        stored = read_seg(orthanc.instance_file(ids[0]))
        np.testing.assert_array_equal(labels_from_seg(stored, volume.shape, volume.affine), labels)
    finally:
        receiver.stop()
        state.close()


# -- end to end: Orthanc -> bridge -> piano-serve -> SEG in Orthanc ---------------------------------------


def _synthetic_mri_series():
    """A synthetic hand MRI (the MRI data generator) written as an MR series."""
    from model_export.synth import SynthConfig, generate_sample

    sample = generate_sample(11, SynthConfig(grid="scanner", scanner_shape=(128, 128, 48)))
    return [encode(ds) for ds in series_datasets(sample.volume)]


def _finish_or_report(state: StateStore, series_uid: str, readiness: dict) -> None:
    """After one bridge round: without an MRI model the service must have been asked and answered 503."""
    record = state.get(series_uid)
    assert record is not None and record.attempts >= 1
    unavailable = readiness.get("unavailable") or (readiness.get("models") or {}).get("unavailable") or {}
    missing = unavailable.get("mri")
    if missing and record.status != "done":
        assert record.status == "pending"
        assert record.error == "service POST /v1/mri: HTTP 503 model_unavailable", record.error
        pytest.skip(f"end to end stops at inference (service answered 503 model_unavailable): {missing}")


def _check_seg_in_orthanc(orthanc: Orthanc, server, state: StateStore, series_uid: str) -> None:
    record = state.get(series_uid)
    assert record.status == "done", record.error
    ids = orthanc.find(Modality="SEG")
    assert ids
    stored = read_seg(orthanc.instance_file(ids[0]))
    assert stored.ReferencedSeriesSequence[0].SeriesInstanceUID == series_uid
    assert len(stored.SegmentSequence) == 20
    labels = httpx.get(f"{server.url}/v1/results/{record.result_id}/labels.nii.gz", timeout=60.0)
    assert labels.status_code == 200
    label_volume = Volume.from_nifti(labels.content)
    np.testing.assert_array_equal(
        labels_from_seg(stored, label_volume.shape, label_volume.affine), np.asarray(label_volume.data)
    )
    # The joints SR went back beside the SEG, in the same study, with the result's joints.
    from piano.io.dicom_sr import joints_from_sr

    (sr_id,) = orthanc.find(Modality="SR")
    sr = pydicom.dcmread(io.BytesIO(orthanc.instance_file(sr_id)))
    assert sr.StudyInstanceUID == stored.StudyInstanceUID
    doc = httpx.get(f"{server.url}/v1/results/{record.result_id}", timeout=60.0).json()
    joints = {j["name"]: j["position_mm"] for j in doc["hands"][0]["joints"]}
    back = joints_from_sr(sr)
    assert max(float(np.abs(back[n] - np.array(joints[n])).max()) for n in joints) < 1e-3
    assert set(record.seg_uids.split()) == {stored.SOPInstanceUID, sr.SOPInstanceUID}


def test_bridge_dicomweb_end_to_end(orthanc, server, readiness, tmp_path):
    instances = _synthetic_mri_series()
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    settings = _settings(tmp_path, orthanc)
    bridge = DicomWebBridge(
        settings,
        StateStore(settings.state_db, RetryPolicy(3, 60.0, 60.0)),
        ServiceClient(server.url, timeout_s=120.0),
        DicomWebClient(settings.dicomweb_url),
    )
    try:
        bridge.run_once()
        _finish_or_report(bridge.state, series_uid, readiness)
        _check_seg_in_orthanc(orthanc, server, bridge.state, series_uid)
        # Polling again does not process the series a second time.
        assert bridge.run_once() == 0
    finally:
        bridge.close()


def test_bridge_dimse_end_to_end(orthanc, server, readiness, tmp_path):
    instances = _synthetic_mri_series()
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    settings = _settings(tmp_path, orthanc, mode="dimse")
    bridge = DimseBridge(
        settings, StateStore(settings.state_db, RetryPolicy(3, 60.0, 60.0)), ServiceClient(server.url, timeout_s=120.0)
    )
    bridge.start()
    try:
        response = httpx.post(
            f"{orthanc.url}/modalities/piano/store",
            json={"Resources": [orthanc.series_id(series_uid)], "Synchronous": True},
            timeout=120.0,
        )
        assert response.status_code == 200, response.text
        bridge.run_once()
        _finish_or_report(bridge.state, series_uid, readiness)
        _check_seg_in_orthanc(orthanc, server, bridge.state, series_uid)
        assert not bridge.receiver.series_dir(series_uid).exists()  # received files removed once done
    finally:
        bridge.close()


def test_bridge_survives_pacs_and_bridge_restarts(orthanc, server, hand_series, tmp_path):
    """The PACS goes down after discovery: a retryable failure; the bridge restarts from its database; the
    PACS comes back: the series is fetched and sent to the service (how far it gets depends on the model)."""
    _, instances = hand_series
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    settings = _settings(tmp_path, orthanc)

    def make() -> DicomWebBridge:
        return DicomWebBridge(
            settings,
            StateStore(settings.state_db, RetryPolicy(5, 0.0, 0.0)),
            ServiceClient(server.url, timeout_s=120.0),
            DicomWebClient(settings.dicomweb_url),
        )

    bridge = make()
    bridge.discover()
    assert bridge.state.get(series_uid).status == "pending"
    orthanc.stop()
    assert bridge.process_due(limit=1) == 1
    record = bridge.state.get(series_uid)
    assert record.status == "pending" and record.attempts == 1
    assert record.error.startswith("PACS WADO-RS: Connect"), record.error
    bridge.close()
    orthanc.start()
    bridge = make()  # a new bridge process on the same state database
    try:
        assert bridge.state.get(series_uid).attempts == 1
        bridge.discover()
        assert bridge.process_due(limit=1) == 1
        record = bridge.state.get(series_uid)
        assert record.attempts == 2
        # Fetched from the PACS this time: whatever happened next was the service's answer.
        assert record.status == "done" or record.error.startswith("service"), record.error
        # The same series is only ever one row, however often QIDO reports it.
        assert [r.series_uid for r in bridge.state.all()].count(series_uid) == 1
    finally:
        bridge.close()


def test_service_client_existing_results(server):
    """What a retry sees: a forgotten result is None; a result without a SEG (a layer result) is final."""
    from service.pacs.client import BridgeError

    client = ServiceClient(server.url, timeout_s=60.0)
    try:
        assert client.existing_result("A" * 32) is None
        made = httpx.post(f"{server.url}/v1/layer", json={}, timeout=60.0)
        assert made.status_code == 200, made.text
        with pytest.raises(BridgeError) as excinfo:
            client.existing_result(made.json()["id"])
        assert not excinfo.value.retryable and "no DICOM SEG" in str(excinfo.value)
    finally:
        client.close()


def test_series_zip_is_what_the_service_reads(hand_series, tmp_path):
    labels, instances = hand_series
    path = tmp_path / "s.zip"
    path.write_bytes(series_zip(instances))
    volume, _ = read_dicom_zip(path)
    assert volume.shape == labels.shape


def test_cli_one_round_logs_no_patient_data(orthanc, server, hand_series, tmp_path):
    """``python -m service.pacs --once`` (the ``piano-pacs`` entry point) with settings from the environment."""
    import os
    import sys

    from service.pacs.state import series_tag

    _, instances = hand_series
    orthanc.upload(instances)
    series_uid = _series_uid(instances)
    env = {
        **os.environ,
        "PIANO_PACS_MODE": "dicomweb",
        "PIANO_PACS_SERVICE_URL": server.url,
        "PIANO_PACS_DICOMWEB_URL": orthanc.dicomweb,
        "PIANO_PACS_STATE_DB": str(tmp_path / "cli.sqlite3"),
        "PIANO_PACS_SERIES_STABLE_S": "0",
        "PIANO_PACS_QIDO_FILTERS": json.dumps({"Modality": "MR", "PatientID": "PIANO-TEST-1"}),
        "PYTHONPATH": str(Path(__file__).resolve().parents[2]),
    }
    run = subprocess.run(
        [sys.executable, "-m", "service.pacs", "--once", "--log-level", "debug"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    state = StateStore(tmp_path / "cli.sqlite3")
    record = state.get(series_uid)
    state.close()
    assert record is not None and record.attempts == 1
    log = run.stdout + run.stderr
    assert series_tag(series_uid) in log
    for secret in (series_uid, record.study_uid, "Test^Hand", "PIANO-TEST-1", "19800101"):
        assert secret not in log
