"""The photos-in-the-wild benchmark's bookkeeping (benchmarks/rgb_wild.py) on hand-built manifests: matching reported
hands to annotated boxes, the counts per split and tag, the review's revision check and the photo checks. No photos
and no models."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import rgb_wild

BOX_A = [0, 0, 100, 100]
BOX_B = [80, 0, 180, 100]  # overlaps A: touching hands


def _c(x: float, y: float) -> np.ndarray:
    return np.array([x, y], dtype=float)


def test_outside_every_box_is_a_false_hand():
    m = rgb_wild.match_hands([_c(50, 50), _c(300, 300)], [BOX_A])
    assert m.kind == ["found", "false"]
    assert m.box_of_hand == [0, None] and m.hand_of_box == [0]


def test_two_hands_in_one_box_count_once():
    m = rgb_wild.match_hands([_c(30, 30), _c(55, 55)], [BOX_A])
    assert m.kind.count("found") == 1 and m.kind.count("duplicate") == 1
    assert m.hand_of_box == [1]  # the nearer the box's centre


def test_overlapping_boxes_each_get_the_nearer_hand():
    # hand 0 lies in both boxes but nearer B's centre; hand 1 only in A
    m = rgb_wild.match_hands([_c(125, 50), _c(40, 50)], [BOX_A, BOX_B])
    assert m.hand_of_box == [1, 0] and m.kind == ["found", "found"]
    # a lone hand in the overlap takes the box whose centre is nearer, the other box stays missed
    m = rgb_wild.match_hands([_c(95, 50)], [BOX_A, BOX_B])
    assert m.hand_of_box == [None, 0]


def test_ignore_region_is_neither_found_nor_false():
    m = rgb_wild.match_hands([_c(300, 300), _c(500, 500)], [BOX_A], ignore=[[280, 280, 320, 320]])
    assert m.kind == ["ignored", "false"] and m.hand_of_box == [None]


def _photo(pid: str, hands: list[dict], split: str = "dev", ignore: list | None = None) -> dict:
    p = {"id": pid, "split": split, "hands": hands, "repo": "o/r", "width": 400, "height": 400}
    if ignore:
        p["ignore"] = ignore
    return p


def test_score_counts_found_misses_false_sides_and_verdicts():
    photos = [
        _photo(
            "a",
            [
                {"box": BOX_A, "side": "right", "tags": []},
                {"box": [200, 200, 260, 260], "side": None, "tags": ["small", "gripping"]},
            ],
        ),
        _photo("b", []),  # no visible hand: a report there is false
        _photo("c", [], ignore=[[0, 0, 50, 50]]),  # a tiny hand there: a report is ignored
    ]
    results = {
        "a": {"centres": [[50, 50], [55, 55]], "sides": ["left", "right"], "seconds": 0.2},
        "b": {"centres": [[10, 10]], "sides": ["right"], "seconds": 0.1},
        "c": {"centres": [[10, 10]], "sides": ["right"], "seconds": 0.3},
    }
    verdicts = {("a", 0): {"verdict": "on_hand"}}
    s = rgb_wild.score(photos, results, verdicts)
    assert (s["visible"], s["found"], s["false"], s["duplicate"], s["ignored"]) == (2, 1, 1, 1, 1)
    assert (s["no_hand_photos"], s["no_hand_photos_reported"]) == (2, 1)
    assert s["misses"] == [("a", 1, ["small", "gripping"])]
    assert s["tag_visible"]["plain"] == 1 and s["tag_found"]["plain"] == 1 and s["tag_found"]["small"] == 0
    # box 0 matched the nearer of the two reports (hand 0, side left): the side disagrees
    assert (s["side_checked"], s["side_right"]) == (1, 0)
    assert s["verdicts"] == {"on_hand": 1}
    assert s["seconds"] == [0.2, 0.1, 0.3]


def test_found_hand_without_a_verdict_is_not_reviewed():
    photos = [_photo("a", [{"box": BOX_A, "side": None, "tags": []}])]
    results = {"a": {"centres": [[50, 50]], "sides": ["right"], "seconds": 0.1}}
    assert rgb_wild.score(photos, results, {})["verdicts"] == {"not_reviewed": 1}


def test_review_of_another_revision_is_not_used(tmp_path: Path):
    review = tmp_path / "review.json"
    rows = [{"photo": "a", "box": 0, "hand": 0, "verdict": "on_hand", "why": "x", "code": "rev1"},
            {"photo": "a", "box": 1, "hand": 1, "verdict": "partly", "why": "y", "code": "rev0"}]  # fmt: skip
    review.write_text(json.dumps({"reviews": rows}))
    verdicts, stale = rgb_wild.load_review(review, "rev1")
    assert set(verdicts) == {("a", 0)} and stale == 1
    verdicts, stale = rgb_wild.load_review(review, "rev1+dirty")  # uncommitted code: nothing counts
    assert verdicts == {} and stale == 2
    assert rgb_wild.load_review(tmp_path / "none.json", "rev1") == ({}, 0)


def test_review_holds_while_the_overlay_is_the_same_drawing(tmp_path: Path):
    drawn = np.zeros((4, 4, 3), np.uint8)
    digest = rgb_wild.overlay_digest(drawn)
    review = tmp_path / "review.json"
    rows = [
        {"photo": p, "box": 0, "hand": 0, "verdict": "on_hand", "why": "x", "code": "rev0", "overlay": digest}
        for p in ("a", "b")
    ]
    review.write_text(json.dumps({"reviews": rows}))
    redrawn = drawn.copy()
    redrawn[0, 0] = 1  # photo b's fits changed: its overlay is another drawing
    verdicts, stale = rgb_wild.load_review(review, "rev1+dirty", {"a": digest, "b": rgb_wild.overlay_digest(redrawn)})
    assert set(verdicts) == {("a", 0)} and stale == 1


def test_quality_flags_are_counted_by_verdict_and_kind():
    photos = [_photo("a", [{"box": BOX_A, "side": None, "tags": []}, {"box": BOX_B, "side": None, "tags": []}])]
    # hand 0 on box A (reviewed partly, flagged), hand 1 on box B (on the hand, not flagged), hand 2 a false hand
    results = {"a": {"centres": [[50, 50], [150, 50], [900, 900]], "sides": ["right"] * 3, "seconds": 0.1,
                     "flags": [["keypoints_inconsistent"], [], ["fingers_collapsed"]]}}  # fmt: skip
    verdicts = {("a", 0): {"verdict": "partly", "hand": 0}, ("a", 1): {"verdict": "on_hand", "hand": 1}}
    s = rgb_wild.score(photos, results, verdicts)
    assert s["flagged"]["partly"] == 1 and s["flagged"]["on_hand"] == 0 and s["flagged"]["false"] == 1


def test_split_is_a_hash_of_the_sha256_and_the_manifest_is_checked(tmp_path: Path):
    sha = hashlib.sha256(b"photo").hexdigest()
    entry = {"id": "a", "sha256": sha, "split": rgb_wild.split_of(sha), "width": 100, "height": 100,
             "hands": [{"box": [0, 0, 50, 50], "side": None, "tags": ["small"]}]}  # fmt: skip
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"photos": [entry]}))
    assert rgb_wild.load_manifest(path)["photos"][0]["id"] == "a"
    other = "holdout" if entry["split"] == "dev" else "dev"
    path.write_text(json.dumps({"photos": [{**entry, "split": other}]}))
    with pytest.raises(ValueError, match="split"):
        rgb_wild.load_manifest(path)
    path.write_text(json.dumps({"photos": [{**entry, "hands": [{"box": [0, 0, 150, 50], "tags": []}]}]}))
    with pytest.raises(ValueError, match="outside"):
        rgb_wild.load_manifest(path)
    path.write_text(json.dumps({"photos": [{**entry, "hands": [{"box": [0, 0, 50, 50], "tags": ["blurry"]}]}]}))
    with pytest.raises(ValueError, match="unknown tags"):
        rgb_wild.load_manifest(path)


def test_committed_manifest_is_consistent():
    manifest = rgb_wild.load_manifest()
    assert 45 <= len(manifest["photos"]) <= 70
    assert {p["split"] for p in manifest["photos"]} == {"dev", "holdout"}


def test_missing_or_changed_photo_is_named(tmp_path: Path):
    good = tmp_path / "a.jpg"
    good.write_bytes(b"one")
    photos = [
        {"id": "a", "file": "a.jpg", "sha256": hashlib.sha256(b"one").hexdigest(), "repo": "o/r", "commit": "c",
         "path": "a.jpg"},
        {"id": "b", "file": "b.jpg", "sha256": "0" * 64, "repo": "o/r", "commit": "c", "path": "x/b.jpg"},
    ]  # fmt: skip
    assert rgb_wild.check_photos(photos[:1], tmp_path) == [good]
    with pytest.raises(SystemExit, match=r"missing .*b\.jpg: o/r@c:x/b\.jpg"):
        rgb_wild.check_photos(photos, tmp_path)
    good.write_bytes(b"two")
    with pytest.raises(SystemExit, match="sha256"):
        rgb_wild.check_photos(photos[:1], tmp_path)


def test_verdict_on_another_reported_hand_is_not_used():
    photos = [_photo("a", [{"box": BOX_A, "side": None, "tags": []}])]
    results = {"a": {"centres": [[300, 300], [50, 50]], "sides": ["right", "left"], "seconds": 0.1}}
    # the box now matches reported hand 1; the verdict was recorded for hand 0
    s = rgb_wild.score(photos, results, {("a", 0): {"verdict": "on_hand", "hand": 0}})
    assert s["verdicts"] == {"not_reviewed": 1}
    s = rgb_wild.score(photos, results, {("a", 0): {"verdict": "on_hand", "hand": 1}})
    assert s["verdicts"] == {"on_hand": 1}
