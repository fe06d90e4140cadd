"""Result routes over real HTTP: an artifact a kind of result does not have is named as such, not as a lost id."""

from __future__ import annotations


def test_missing_artifact_of_an_existing_result_is_artifact_not_available(http):
    doc = http.post("/v1/layer", json={}).json()
    base = doc["result_url"]
    for artifact in ("labels.nii.gz", "labels.seg.nrrd", "seg.dcm", "sr.dcm", "labels.png", "overlay.png",
                     "volume.nii.gz"):  # fmt: skip
        response = http.get(f"{base}/{artifact}")
        assert response.status_code == 404, artifact
        body = response.json()
        assert body["error"] == "artifact_not_available", body
        assert artifact in body["detail"]
        if artifact != "volume.nii.gz":
            assert "mesh.glb" in body["detail"] and "preview.png" in body["detail"]  # what it does have
    assert http.get(f"{base}/mesh.glb").content[:4] == b"glTF"
    obj = http.get(f"{base}/mesh.obj")  # the layer's frame is no patient's: no SPACE tag, and none to ask for
    assert obj.status_code == 200 and obj.text.count("\no ") == 20 and "SPACE=" not in obj.text
    refused = http.get(f"{base}/mesh.obj", params={"space": "lps"})
    assert refused.status_code == 400 and refused.json()["error"] == "bad_space"
    import io
    import zipfile

    stl = zipfile.ZipFile(io.BytesIO(http.get(f"{base}/bones.stl.zip").content))
    assert len(stl.namelist()) == 20 and b"SPACE=" not in stl.read("carpal.stl")[:80]
    assert http.get(f"{base}/mesh.glb", params={"hand": 1}).json()["error"] == "not_found"
    gone = http.get("/v1/results/AAAAAAAAAAAAAAAAAAAAAA/seg.dcm")
    assert gone.status_code == 404 and gone.json()["error"] == "not_found"


def test_label_table_in_every_format(http):
    from piano.io.label_table import LABEL_TABLE

    doc = http.get("/v1/label-table.json").json()
    assert [(e["value"], e["name"]) for e in doc["labels"]] == [(e.value, e.name) for e in LABEL_TABLE]
    ctbl = http.get("/v1/label-table.ctbl")
    assert ctbl.status_code == 200 and ctbl.text.splitlines()[3].split()[:2] == ["1", "carpal"]
    itksnap = http.get("/v1/label-table.txt")
    assert itksnap.status_code == 200 and '"dis5"' in itksnap.text
    unknown = http.get("/v1/label-table.xml")
    assert unknown.status_code == 404 and unknown.json()["error"] == "not_found" and "ctbl" in unknown.json()["detail"]


def test_readyz_is_503_for_a_route_whose_models_are_missing(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.service.conftest import layer_only_settings

    with TestClient(create_app(layer_only_settings(tmp_path, mri_model_dir=tmp_path / "no-mri"))) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        mri = ready.json()["routes"]["mri"]
        assert mri["ready"] is False and "encoder is missing" in mri["reason"]
        assert ready.json()["routes"]["layer"]["ready"] is True
        assert client.get("/readyz", params={"route": "layer"}).status_code == 200
        assert client.get("/readyz", params={"route": "mri"}).status_code == 503
        refused = client.post("/v1/mri", files={"file": ("a.nii", b"x" * 100)})
        assert refused.status_code == 503 and refused.json()["error"] == "model_unavailable"
        assert client.get("/healthz").json() == {"status": "ok"}
