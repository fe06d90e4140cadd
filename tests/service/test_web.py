"""The web viewer in a real browser: Debian's headless Chromium driven by Playwright, against the real service.

Screenshots are saved under ``artifacts/test-screenshots/`` for people to look at.
"""

from __future__ import annotations

import base64
import functools
import gzip
import http.server
import io
import shutil
import threading
from pathlib import Path

import httpx
import nibabel as nib
import numpy as np
import pytest
from PIL import Image

from .conftest import ROOT, free_port, start_server

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
PHOTOS = ROOT.parent / "shared" / "hand_photos"
SHOTS = ROOT / "artifacts" / "test-screenshots"
STATIC = ROOT / "service" / "web" / "static"
BACKGROUND = np.array([0x20, 0x26, 0x2B])

playwright_api = pytest.importorskip("playwright.sync_api")
if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--disable-quic",
            ],
        )
        yield b
        b.close()


@pytest.fixture()
def page(browser):
    context = browser.new_context(viewport={"width": 1400, "height": 950}, accept_downloads=True)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    yield pg
    context.close()


def _canvas_pixels(page, selector: str) -> np.ndarray:
    data_url = page.eval_on_selector(selector, "c => c.toDataURL('image/png')")
    png = base64.b64decode(data_url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _bone_pixels(rgb: np.ndarray) -> int:
    """Pixels that are neither the 3D background nor grey: the bones are coloured per bone."""
    not_background = np.abs(rgb - BACKGROUND).sum(axis=2) > 30
    coloured = (rgb.max(axis=2) - rgb.min(axis=2)) > 25
    return int(np.count_nonzero(not_background & coloured))


def _run_upload(page, base_url: str, file: Path, name: str, api: str | None = None) -> str:
    url = f"{base_url}/" + (f"index.html?api={api}" if api else "")
    page.goto(url)
    page.set_input_files("#file", str(file))
    page.wait_for_function(
        "document.body.dataset.result || document.querySelector('#status').classList.contains('error')",
        timeout=180_000,
    )
    status = page.inner_text("#status")
    page.wait_for_timeout(600)  # a few animation frames for the 3D view
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)
    assert not status.startswith("Error"), status
    assert page.errors == []
    return page.evaluate("document.body.dataset.result")


def _check_downloads(page, server_url: str, expect_labels_suffix: str) -> tuple[dict, bytes]:
    glb = page.get_attribute("#dl-glb", "href")
    labels = page.get_attribute("#dl-labels", "href")
    doc = page.get_attribute("#dl-json", "href")
    with httpx.Client(timeout=30) as client:
        body = client.get(glb).content
        assert body[:4] == b"glTF"
        result = client.get(doc).json()
        assert result["hands"] and len(result["hands"][0]["joints"]) == 25
        assert labels.endswith(expect_labels_suffix)
        lab = client.get(labels).content
    return result, lab


@pytest.fixture(scope="module")
def mri_file(tmp_path_factory) -> Path:
    from model_export.synth import SynthConfig, generate_sample

    sample = generate_sample(20261213, SynthConfig(grid="scanner", scanner_shape=(160, 160, 96)))
    path = tmp_path_factory.mktemp("web") / "hand.nii.gz"
    nib.save(nib.Nifti1Image(sample.volume.data, sample.volume.affine), path)
    return path


def test_page_is_accessible_without_input(server, page):
    page.goto(f"{server.url}/")
    assert page.title().startswith("piano-serve")
    # every form control has a label, the drop zone is keyboard reachable
    unlabeled = page.evaluate(
        "[...document.querySelectorAll('input:not([type=file]):not([type=checkbox]), select')]"
        ".filter(e => !document.querySelector(`label[for=${e.id}]`)).map(e => e.id)"
    )
    assert unlabeled == []
    page.keyboard.press("Tab")
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") in {"drop", "side"}
    assert page.errors == []


def test_mri_upload_shows_bones_slices_and_downloads(server, readiness, page, mri_file):
    if "mri_encoder" not in readiness["models"]:
        pytest.fail(f"the MRI pipeline is not loaded: {readiness['models']['unavailable'].get('mri')}")
    _run_upload(page, server.url, mri_file, "web_mri")
    assert _bone_pixels(_canvas_pixels(page, "#canvas3d")) > 2000
    labelled = [_bone_pixels(_canvas_pixels(page, f"#slice-{a}")) for a in range(3)]
    assert min(labelled) > 20, labelled  # every slice through the cursor shows label colours
    result, lab = _check_downloads(page, server.url, ".nii.gz")
    labels = nib.Nifti1Image.from_bytes(gzip.decompress(lab))
    assert labels.shape == nib.load(mri_file).shape
    # The fingers the result says not to rely on are named in the summary and marked in the bone toggles.
    uncertain = result["hands"][0]["extras"]["fingers_uncertain"]
    shown = page.evaluate(
        "[...document.querySelectorAll('#hand-info dt')].filter(e => e.textContent === 'uncertain fingers')"
        ".map(e => e.nextElementSibling.textContent)"
    )
    assert shown == [", ".join(uncertain) or "none"]
    marked = page.eval_on_selector_all(".finger.uncertain", "els => els.map(e => e.textContent.trim().split(' ')[0])")
    assert sorted(marked) == sorted(uncertain)
    assert set(np.unique(np.asarray(labels.dataobj))) <= set(range(21))
    # toggling a finger hides its bones
    before = _bone_pixels(_canvas_pixels(page, "#canvas3d"))
    for finger in "12345":
        page.uncheck(f"input[data-finger='{finger}']")
    page.wait_for_timeout(300)
    assert _bone_pixels(_canvas_pixels(page, "#canvas3d")) < before


def test_mri_panes_trust_and_measurements(server, readiness, page, mri_file):
    """Panes carry orientation letters, window/level changes the pixels, the trust state, the research notice
    and the measurement table (with units) are shown."""
    if "mri_encoder" not in readiness["models"]:
        pytest.fail(f"the MRI pipeline is not loaded: {readiness['models']['unavailable'].get('mri')}")
    _run_upload(page, server.url, mri_file, "web_mri_panes")
    letters = [page.eval_on_selector(f"#markers-{a}", "b => ['left','right','top','bottom'].map(c => "
                                     "b.querySelector('.' + c).textContent).join('')") for a in range(3)]  # fmt: skip
    assert letters == ["RLAP", "RLSI", "APSI"]  # radiological: the patient's right on the screen's left
    assert page.is_visible("#research-notice") and "not a medical device" in page.inner_text("#research-notice")
    assert page.get_attribute("#trust", "data-trust") in {"trusted", "caution", "untrusted"}
    page.click("#measurements summary")
    assert page.eval_on_selector_all("#bone-table tbody tr", "rows => rows.length") == 20
    assert "(mm)" in page.inner_text("#bone-table") and "(°)" in page.inner_text("#angle-table")
    page.fill("#opacity", "0")
    page.dispatch_event("#opacity", "input")
    before = _canvas_pixels(page, "#slice-0")
    page.select_option("#wl-preset", "soft")
    after = _canvas_pixels(page, "#slice-0")
    assert after.mean() > before.mean() + 5  # half the window: brighter
    # right-drag to the left narrows the window further
    page.locator("#slice-0").scroll_into_view_if_needed()
    box = page.locator("#slice-0").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down(button="right")
    page.mouse.move(x - 60, y, steps=4)
    page.mouse.up(button="right")
    assert "width" in page.inner_text("#wl-readout")
    assert not np.array_equal(_canvas_pixels(page, "#slice-0"), after)
    assert page.errors == []


def test_panes_follow_the_patient_not_the_voxel_order(server, readiness, page, mri_file, tmp_path):
    """The same scan stored with its voxel axes reversed (another affine, the same world): the panes show the
    same picture, in patient orientation."""
    if "mri_encoder" not in readiness["models"]:
        pytest.fail(f"the MRI pipeline is not loaded: {readiness['models']['unavailable'].get('mri')}")
    image = nib.load(mri_file)
    data, affine = np.asarray(image.dataobj), image.affine.copy()
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    flip[:3, 3] = [data.shape[0] - 1, 0, data.shape[2] - 1]
    flipped = tmp_path / "flipped.nii.gz"
    nib.save(nib.Nifti1Image(data[::-1, :, ::-1].copy(), affine @ flip), flipped)
    centre = (affine[:3, :3] @ (np.array(data.shape) // 2) + affine[:3, 3]).tolist()  # a voxel centre of both
    pictures = []
    for name, path in (("web_orient_a", mri_file), ("web_orient_b", flipped)):
        _run_upload(page, server.url, path, name)
        page.fill("#opacity", "0")
        page.dispatch_event("#opacity", "input")
        page.select_option("#wl-preset", "full")  # the automatic window samples the voxels in file order
        page.evaluate(f"window.pianoViewer.slices.setCursorWorld({centre})")
        pictures.append([_canvas_pixels(page, f"#slice-{a}") for a in range(3)])
    for a, b in zip(*pictures, strict=True):
        assert a.shape == b.shape and np.array_equal(a, b)


def _alter_hands(page, change) -> None:
    """Every hand of the result documents the page fetches passed through ``change`` (in place) on its way."""

    def route_handler(route):
        response = route.fetch()
        if response.status != 200 or "application/json" not in response.headers.get("content-type", ""):
            return route.fulfill(response=response)
        doc = response.json()
        for hand in doc.get("hands", []):
            change(hand)
        route.fulfill(response=response, json=doc)

    page.route("**/v1/results/*", route_handler)


def test_untrusted_result_shows_its_warning(server, readiness, page, mri_file):
    """A result that says its bone fit was not used (as the pipeline does when no fit is trusted) is shown as
    not to be relied on: the result document is altered on its way to the page."""
    if "mri_encoder" not in readiness["models"]:
        pytest.fail(f"the MRI pipeline is not loaded: {readiness['models']['unavailable'].get('mri')}")

    def untrusted(hand):
        hand["extras"]["refinement"] = "joints"
        hand["extras"]["fingers_uncertain"] = ["thumb", "index", "middle", "ring", "little"]
        hand["beta"][0] = -1625.0

    _alter_hands(page, untrusted)
    _run_upload(page, server.url, mri_file, "web_untrusted")
    assert page.get_attribute("#trust", "data-trust") == "untrusted"
    text = page.inner_text("#trust")
    assert "Do not rely" in text and "bone fit was not used" in text and "β0 = -1625" in text


def test_flagged_photo_hand_shows_its_quality_warning(server, readiness, page):
    """A photo hand whose fit quality is flagged (extras.quality, as piano.rgb.quality raises it on merged or
    collapsed fits) is shown with a caution and the flag named: the result document is altered on its way."""
    if "rgb_detector" not in readiness["models"]:
        pytest.fail(f"the photo pipeline is not loaded: {readiness['models']['unavailable'].get('rgb')}")

    def flagged(hand):
        hand["extras"]["quality"] = hand["extras"]["quality"] | {"ok": False, "flags": ["overlaps_hand"]}
        hand["confidence"] = 0.99

    _alter_hands(page, flagged)
    _run_upload(page, server.url, PHOTOS / "photo3.jpg", "web_flagged")
    assert page.get_attribute("#trust", "data-trust") == "caution"
    assert "overlaps another reported hand" in page.inner_text("#trust")
    shown = page.eval_on_selector_all(
        "#hand-info dt", "els => els.filter(e => e.textContent === 'fit quality').map(e => e.nextSibling.textContent)"
    )
    assert shown == ["overlaps_hand"]


def test_two_hand_photo_shows_each_hand_through_the_picker(server, readiness, page):
    if "rgb_detector" not in readiness["models"]:
        pytest.fail(f"the photo pipeline is not loaded: {readiness['models']['unavailable'].get('rgb')}")
    _run_upload(page, server.url, PHOTOS / "photo1.jpg", "web_two_hands")
    options = page.eval_on_selector_all("#hand-pick option", "os => os.map(o => o.textContent)")
    assert len(options) >= 2 and page.is_visible("#hand-pick")
    first = _canvas_pixels(page, "#canvas3d")
    page.select_option("#hand-pick", "1")
    page.wait_for_function("document.body.dataset.hand === '1'", timeout=60_000)
    page.wait_for_timeout(600)
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "web_two_hands_second.png"), full_page=True)
    second = _canvas_pixels(page, "#canvas3d")
    assert _bone_pixels(second) > 1000 and not np.array_equal(first, second)
    assert page.get_attribute("#overlay", "src").endswith("overlay.png?hand=1")
    assert page.inner_text("#dl-labels") == "Bone labels (PNG)" and page.get_attribute("#dl-labels", "href").endswith(
        "labels.png?hand=1"
    )
    assert page.errors == []


def test_dragging_a_joint_refits_the_hand(server, readiness, page):
    """Drag the index fingertip in the 3D view: the page posts a refit, shows the new result, and the
    fingertip lands within 2 mm of where it was dropped."""
    if "rgb_detector" not in readiness["models"]:
        pytest.fail(f"the photo pipeline is not loaded: {readiness['models']['unavailable'].get('rgb')}")
    first = _run_upload(page, server.url, PHOTOS / "photo3.jpg", "web_refit_before")
    page.check("#edit-joints")
    page.locator("#canvas3d").scroll_into_view_if_needed()
    x, y = page.evaluate("window.pianoViewer.view.screenOfJoint('dis2_end')")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 25, y + 10, steps=5)
    page.mouse.up()
    page.wait_for_function(f"document.body.dataset.result && document.body.dataset.result !== '{first}'",
                           timeout=60_000)  # fmt: skip
    page.wait_for_function("document.body.dataset.hand === '0'", timeout=60_000)
    page.wait_for_timeout(600)
    page.screenshot(path=str(SHOTS / "web_refit_after.png"), full_page=True)
    dropped = np.array(page.evaluate("window.pianoViewer.lastDrop()")["dis2_end"])
    doc = httpx.get(f"{server.url}/v1/results/{page.evaluate('document.body.dataset.result')}", timeout=30).json()
    assert doc["refit_of"]["id"] == first
    tip = next(j for j in doc["hands"][0]["joints"] if j["name"] == "dis2_end")
    before = httpx.get(f"{server.url}/v1/results/{first}", timeout=30).json()
    old_tip = next(j for j in before["hands"][0]["joints"] if j["name"] == "dis2_end")
    assert np.linalg.norm(dropped - np.array(old_tip["position_mm"])) > 3.0  # the drag moved it
    assert np.linalg.norm(np.array(tip["position_mm"]) - dropped) < 2.0
    assert "Refit done" in page.inner_text("#status") and page.errors == []


def test_dicom_zip_upload_shows_slices_from_the_service(server, readiness, page, mri_file, tmp_path):
    if "mri_encoder" not in readiness["models"]:
        pytest.fail(f"the MRI pipeline is not loaded: {readiness['models']['unavailable'].get('mri')}")
    from piano.io.volume import Volume

    from .dicom_series import series_datasets, series_zip

    image = nib.load(mri_file)
    volume = Volume(np.asarray(image.dataobj), image.affine)
    dicom = series_zip(tmp_path / "hand.zip", series_datasets(volume))
    result_id = _run_upload(page, server.url, dicom, "web_dicom")
    # the browser cannot read DICOM: the slices come from the service's NIfTI of the decoded series
    doc = httpx.get(f"{server.url}/v1/results/{result_id}", timeout=30).json()
    served = nib.Nifti1Image.from_bytes(gzip.decompress(httpx.get(server.url + doc["input"]["volume_url"]).content))
    np.testing.assert_allclose(served.affine, doc["input"]["affine"], atol=1e-4)
    assert min(_bone_pixels(_canvas_pixels(page, f"#slice-{a}")) for a in range(3)) > 20


def test_photo_upload_shows_overlay(server, readiness, page):
    if "rgb_detector" not in readiness["models"]:
        pytest.fail(f"the photo pipeline is not loaded: {readiness['models']['unavailable'].get('rgb')}")
    photo = PHOTOS / "photo3.jpg"
    _run_upload(page, server.url, photo, "web_photo")
    assert _bone_pixels(_canvas_pixels(page, "#canvas3d")) > 1000
    assert page.evaluate("document.querySelector('#overlay').naturalWidth") > 0
    _check_downloads(page, server.url, ".png")


def test_page_from_another_origin_through_cors(tmp_path, page):
    origin_port = free_port()
    handler = functools.partial(_QuietHandler, directory=str(STATIC))
    static_server = http.server.ThreadingHTTPServer(("127.0.0.1", origin_port), handler)
    threading.Thread(target=static_server.serve_forever, daemon=True).start()
    origin = f"http://127.0.0.1:{origin_port}"
    api = start_server(tmp_path, {"PIANO_SERVE_CORS_ORIGINS": origin})
    try:
        photo = PHOTOS / "photo3.jpg"
        _run_upload(page, origin, photo, "web_cors", api=api.url)
        assert _bone_pixels(_canvas_pixels(page, "#canvas3d")) > 1000
    finally:
        api.stop()
        static_server.shutdown()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass
