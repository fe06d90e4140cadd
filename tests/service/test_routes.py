"""Result routes over real HTTP: an artifact a kind of result does not have is named as such, not as a lost id."""

from __future__ import annotations


def test_missing_artifact_of_an_existing_result_is_artifact_not_available(http):
    doc = http.post("/v1/layer", json={}).json()
    base = doc["result_url"]
    for artifact in ("labels.nii.gz", "seg.dcm", "labels.png", "overlay.png", "volume.nii.gz"):
        response = http.get(f"{base}/{artifact}")
        assert response.status_code == 404, artifact
        body = response.json()
        assert body["error"] == "artifact_not_available", body
        assert artifact in body["detail"]
        if artifact != "volume.nii.gz":
            assert "mesh.glb" in body["detail"] and "preview.png" in body["detail"]  # what it does have
    assert http.get(f"{base}/mesh.glb").content[:4] == b"glTF"
    assert http.get(f"{base}/mesh.glb", params={"hand": 1}).json()["error"] == "not_found"
    gone = http.get("/v1/results/AAAAAAAAAAAAAAAAAAAAAA/seg.dcm")
    assert gone.status_code == 404 and gone.json()["error"] == "not_found"
