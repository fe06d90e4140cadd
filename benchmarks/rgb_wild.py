"""Photos in the wild (issue 30): how many of the visible hands the RGB path finds, whether it reports hands where
there are none, and whether the bones sit on the hand; writes benchmarks/results/rgb_wild.md.

Run (after set-up built artifacts/rgb/)::

    PIANO_MODEL=../shared/piano_model/PIANO_RIGHT_dict.pkl OMP_NUM_THREADS=1 \\
        .venv/bin/python -m benchmarks.rgb_wild --photos PHOTO_DIR --out OVERLAY_DIR [--split dev|holdout|all]

The photos are real photographs from public hand- and body-pose repositories' demo, example and test folders,
listed in ``benchmarks/rgb_wild_manifest.json`` (repository, commit, path, sha256; the photos themselves are not
committed: ``--fetch-list`` prints where each comes from). Each photo's sha256 is checked against the manifest. Per
visible hand the manifest has a box drawn by looking at the photo (a hand counts as visible when a person could
place its bones: the palm and most fingers in view), the side where it is obvious, and tags for what makes it hard
(``TAGS``). The split (``dev``: what the project may tune on; ``holdout``: what it may not) is a hash of the
sha256 (:func:`split_of`), not a choice made after seeing results.

Every photo goes through :func:`piano.rgb.pipeline.predict` with the models the service uses (the set-up
detector, the committed regressor and keypoint map; one onnxruntime thread). A reported hand matches an annotated
box when the centre of its 21 detected keypoints lies inside the box, one hand per box (:func:`match_hands`); a
reported hand inside an already matched box is a duplicate, one inside an ``ignore`` region of the manifest (a hand
too small, blurred or hidden to count as visible) is ignored, and one anywhere else is a false hand. Per split:
hands found over hands visible, false hands, duplicates, misses per tag, side agreement where the side is
annotated, and the time per photo (``predict`` with rendering, wall clock, p50/p90).

Bones on the hand: every overlay written to ``--out`` (the bones, the PIANO skeleton in white, the detector's
keypoints in red, the annotated boxes in green and each reported hand's index) is looked at, and the verdict per
found hand is recorded in ``benchmarks/rgb_wild_review.json`` (``on_hand``, ``partly`` or ``off_hand``, why, and
the code revision and the overlay's digest reviewed: :func:`code_revision`, :func:`overlay_digest`). A verdict
holds while the photo's overlay is the same drawing (the same fits) or the code revision is the one reviewed; any
other verdict, or a found hand without one, counts as not reviewed, never as on the hand. Each reported hand's fit
quality flags (``extras.quality``) are counted against the verdicts.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export.machine import git_revision

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "benchmarks" / "rgb_wild_manifest.json"
REVIEW = ROOT / "benchmarks" / "rgb_wild_review.json"
TABLE = ROOT / "benchmarks" / "results" / "rgb_wild.md"
SPLITS = ("dev", "holdout")
SIDE_FLAG = "side_disagrees_with_arm"  # a flag on the side, not on the bones: counted against the sides
TAGS = {
    "plain": "nothing in the way: palm and fingers in clear view",
    "two_hands": "one of two hands of a person that are both visible",
    "touching": "touches, clasps or overlaps another hand",
    "gripping": "holds an object, part of the palm or fingers hidden by it",
    "small": "under about 60 px across in the photo",
    "glove": "in a glove",
    "greyscale": "greyscale capture",
    "crop": "cut by the photo's edge or a tight crop without the forearm",
    "partly_hidden": "partly hidden by something other than a held object, or seen edge-on",
    "dark": "under-exposed capture",
}
VERDICTS = ("on_hand", "partly", "off_hand")
# what the RGB path's result depends on: a review is valid for the last commit that touched these
CODE_PATHS = ("piano", "models", "model_export/rgb")
# issue 30's acceptance
TARGET_FOUND = 0.80
TARGET_ON_HAND = 0.95


def split_of(sha256: str) -> str:
    """``dev`` or ``holdout`` from a photo's sha256: the first byte of sha256("rgb_wild:" + sha256), even or odd."""
    return SPLITS[hashlib.sha256(f"rgb_wild:{sha256}".encode()).digest()[0] % 2]


def load_manifest(path: Path = MANIFEST) -> dict:
    """The manifest, checked: unique ids, known tags, boxes inside the photo, the split of each photo its hash's."""
    manifest = json.loads(path.read_text())
    ids = [p["id"] for p in manifest["photos"]]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: duplicate photo ids {sorted(i for i, n in Counter(ids).items() if n > 1)}")
    for p in manifest["photos"]:
        if p["split"] != split_of(p["sha256"]):
            raise ValueError(f"{path}: {p['id']} has split {p['split']}, its sha256 gives {split_of(p['sha256'])}")
        for box in [h["box"] for h in p["hands"]] + p.get("ignore", []):
            x0, y0, x1, y1 = box
            if not (0 <= x0 < x1 <= p["width"] and 0 <= y0 < y1 <= p["height"]):
                raise ValueError(f"{path}: {p['id']} box {box} outside {p['width']}x{p['height']}")
        for h in p["hands"]:
            unknown = set(h["tags"]) - set(TAGS)
            if unknown:
                raise ValueError(f"{path}: {p['id']} unknown tags {sorted(unknown)}")
    return manifest


def select(manifest: dict, split: str) -> list[dict]:
    return [p for p in manifest["photos"] if split == "all" or p["split"] == split]


def check_photos(photos: list[dict], photo_dir: Path) -> list[Path]:
    """The file of each photo in ``photo_dir``, its sha256 checked.

    Raises:
        SystemExit: a photo is missing or differs from the manifest (names each, with where to get it).
    """
    paths, problems = [], []
    for p in photos:
        path = photo_dir / p["file"]
        if not path.is_file():
            problems.append(f"  missing {path}: {p['repo']}@{p['commit']}:{p['path']}")
        else:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            if digest != p["sha256"]:
                problems.append(f"  {path}: sha256 {digest[:16]}..., the manifest has {p['sha256'][:16]}... "
                                f"(from {p['repo']}@{p['commit']}:{p['path']})")  # fmt: skip
        paths.append(path)
    if problems:
        head = f"{len(problems)} of {len(photos)} photos missing or not the manifest's (--fetch-list lists the sources)"
        raise SystemExit(head + ":\n" + "\n".join(problems))
    return paths


@dataclass
class Match:
    """One photo's reported hands against its annotated boxes."""

    box_of_hand: list[int | None]  # per reported hand: the box it matched, or None
    # per reported hand: "found", "duplicate" (its box already matched), "ignored" (in no box but in a region of a
    # hand too small or hidden to count) or "false" (anywhere else)
    kind: list[str]
    hand_of_box: list[int | None] = field(default_factory=list)  # per box: the reported hand matched, or None


def _inside(point: np.ndarray, box: list[float]) -> bool:
    return bool(box[0] <= point[0] <= box[2] and box[1] <= point[1] <= box[3])


def match_hands(centres: list[np.ndarray], boxes: list[list[float]], ignore: list[list[float]] | tuple = ()) -> Match:
    """Match reported hands (their keypoints' centres, pixels) to annotated boxes, one hand per box.

    A hand can match a box that contains its centre; pairs are taken closest first (distance from the box's
    centre over the box's diagonal), so two overlapping boxes of touching hands each get the nearer hand. A hand
    inside some box whose boxes are all taken is a duplicate; a hand inside no box but inside an ``ignore`` region
    (a hand there, too small or hidden to count as visible) is ignored; a hand anywhere else is a false hand.
    """
    pairs = []
    for i, c in enumerate(centres):
        for j, b in enumerate(boxes):
            if _inside(c, b):
                mid = np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
                pairs.append((float(np.linalg.norm(c - mid) / np.hypot(b[2] - b[0], b[3] - b[1])), i, j))
    box_of_hand: list[int | None] = [None] * len(centres)
    hand_of_box: list[int | None] = [None] * len(boxes)
    for _, i, j in sorted(pairs):
        if box_of_hand[i] is None and hand_of_box[j] is None:
            box_of_hand[i], hand_of_box[j] = j, i
    inside_any = {i for _, i, _ in pairs}
    kind = []
    for i, c in enumerate(centres):
        if box_of_hand[i] is not None:
            kind.append("found")
        elif i in inside_any:
            kind.append("duplicate")
        else:
            kind.append("ignored" if any(_inside(c, b) for b in ignore) else "false")
    return Match(box_of_hand, kind, hand_of_box)


def code_revision(root: Path = ROOT) -> str:
    """The last commit touching what the RGB path's result depends on (``CODE_PATHS``), ``+dirty`` with
    uncommitted changes there; ``unknown`` outside a git checkout."""
    return git_revision(root, CODE_PATHS)


def head_commit(root: Path = ROOT) -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, check=True, capture_output=True,
                              text=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def overlay_digest(overlay: np.ndarray) -> str:
    """The sha256 of a photo's overlay as drawn (bones, skeleton, keypoints; before the benchmark's boxes): the
    same digest means the same fits, so a verdict on it still holds."""
    return hashlib.sha256(np.ascontiguousarray(overlay, dtype=np.uint8).tobytes()).hexdigest()


def load_review(
    path: Path, revision: str, overlays: dict[str, str] | None = None
) -> tuple[dict[tuple[str, int], dict], int]:
    """Verdicts per (photo id, box index) that still hold, and how many do not: a verdict holds when it was
    recorded for ``revision`` (committed), or for an overlay with the digest the photo's overlay has now
    (``overlays``: photo id -> :func:`overlay_digest`)."""
    if not path.is_file():
        return {}, 0
    verdicts, stale = {}, 0
    for r in json.loads(path.read_text())["reviews"]:
        if r["verdict"] not in VERDICTS:
            raise ValueError(f"{path}: {r['photo']} box {r['box']}: unknown verdict {r['verdict']!r}")
        same_code = r["code"] == revision and not revision.endswith("+dirty")
        same_overlay = (
            overlays is not None and r.get("overlay") is not None and overlays.get(r["photo"]) == r["overlay"]
        )
        if not (same_code or same_overlay):
            stale += 1
            continue
        verdicts[(r["photo"], int(r["box"]))] = r
    return verdicts, stale


def score(photos: list[dict], results: dict[str, dict], verdicts: dict[tuple[str, int], dict]) -> dict:
    """The figures of one split: ``results[id]`` has ``centres`` (per reported hand), ``sides`` and ``seconds``."""
    s: dict = dict.fromkeys(("visible", "found", "false", "duplicate", "ignored", "no_hand_photos",
                             "no_hand_photos_reported", "side_checked", "side_right", "side_wrong_flagged",
                             "side_right_flagged"), 0)  # fmt: skip
    s.update(photos=len(photos), misses=[], false_hands=[], tag_visible=Counter(), tag_found=Counter(),
             verdicts=Counter(), flagged=Counter(), seconds=[])  # fmt: skip
    for p in photos:
        r = results[p["id"]]
        boxes = [h["box"] for h in p["hands"]]
        m = match_hands([np.asarray(c, dtype=float) for c in r["centres"]], boxes, p.get("ignore", []))
        s["visible"] += len(boxes)
        s["seconds"].append(r["seconds"])
        if not boxes:
            s["no_hand_photos"] += 1
            s["no_hand_photos_reported"] += int("false" in m.kind)
        every_flag = r.get("flags") or [[] for _ in m.kind]
        flags = [[f for f in fl if f != SIDE_FLAG] for fl in every_flag]  # the flags on the fit itself
        for i, k in enumerate(m.kind):
            if k in ("false", "duplicate"):
                s["flagged"][k] += int(bool(flags[i]))
            if k == "false":
                s["false"] += 1
                s["false_hands"].append((p["id"], i))
            elif k in ("duplicate", "ignored"):
                s[k] += 1
        for j, h in enumerate(p["hands"]):
            tags = h["tags"] or ["plain"]
            s["tag_visible"].update(tags)
            i = m.hand_of_box[j]
            if i is None:
                s["misses"].append((p["id"], j, tags))
                continue
            s["found"] += 1
            s["tag_found"].update(tags)
            if h.get("side") in ("left", "right"):
                s["side_checked"] += 1
                right = r["sides"][i] == h["side"]
                s["side_right"] += int(right)
                s["side_right_flagged" if right else "side_wrong_flagged"] += int(SIDE_FLAG in every_flag[i])
            v = verdicts.get((p["id"], j))
            if v is not None and int(v.get("hand", i)) != i:  # the verdict was on another reported hand
                v = None
            verdict = v["verdict"] if v else "not_reviewed"
            s["verdicts"][verdict] += 1
            s["flagged"][verdict] += int(bool(flags[i]))
    return s


def _ratio(a: int, b: int) -> str:
    return f"{a}/{b} ({a / b:.0%})" if b else f"{a}/0"


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def table(manifest: dict, split: str, results: dict, per_split: dict[str, dict], meta: dict, stale: int) -> str:
    rows = list(per_split)
    lines = [
        "# RGB path: photos in the wild",
        "",
        f"Measured {meta['date']} with `python -m benchmarks.rgb_wild --split {split}` at commit {meta['head']} "
        f"(code revision {meta['code'][:12]}: the last commit touching {', '.join(CODE_PATHS)}) on {meta['cpu']} "
        f"({meta['cores']} cores, CPython {meta['python']}, onnxruntime {meta['ort']}); onnxruntime on one thread. "
        f"1-minute load average at the start: {meta['load']:.1f} (other jobs share the machine).",
        "",
        f"{len(manifest['photos'])} real photographs from public hand- and body-pose repositories' demo, example and "
        "test folders (`benchmarks/rgb_wild_manifest.json`: repository, commit, path, sha256; the photos are not "
        "committed). Per visible hand (palm and most fingers in view, so a person could place its bones) a box drawn "
        "by looking at the photo and tags; split by a hash of the sha256: `dev` (the project may tune on it) and "
        "`holdout` (it may not). A reported hand is found when the centre of its detected keypoints lies in a box, "
        "one hand per box; in a box already matched it is a duplicate; in no box but in an ignore region of the "
        "manifest (a hand there too small, blurred or hidden to count as visible) it is ignored; anywhere else it is "
        "a false hand. Bones on the hand: "
        "the verdicts of `benchmarks/rgb_wild_review.json`, from looking at every overlay, used where the photo's "
        "overlay is still the one looked at (same sha256 of the drawing) or the code revision is the one reviewed; "
        "a found hand without one counts as not reviewed. Time: `piano.rgb.predict` per photo with rendering, "
        "wall clock.",
        "",
        f"Targets (issue 30): found / visible >= {TARGET_FOUND:.2f}, no false hands, bones on the hand for >= "
        f"{TARGET_ON_HAND:.0%} of found hands, on dev and on holdout alike.",
        "",
        "| split | photos | visible hands | found / visible | false hands | duplicates | ignored | photos without a "
        "visible hand: a false hand reported | bones on the hand | partly | off the hand | not reviewed | side right "
        "| p50 s | p90 s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for name in rows:
        s = per_split[name]
        v = s["verdicts"]
        lines.append(
            f"| {name} | {s['photos']} | {s['visible']} | {_ratio(s['found'], s['visible'])} | {s['false']} | "
            f"{s['duplicate']} | {s['ignored']} | {s['no_hand_photos_reported']}/{s['no_hand_photos']} | "
            f"{_ratio(v['on_hand'], s['found'])} | {v['partly']} | {v['off_hand']} | {v['not_reviewed']} | "
            f"{_ratio(s['side_right'], s['side_checked'])} | {_pct(s['seconds'], 50):.2f} | "
            f"{_pct(s['seconds'], 90):.2f} |"
        )
    if stale:
        lines += [
            "",
            f"{stale} recorded verdicts are for another code revision (or uncommitted code) and were not used.",
        ]
    lines += ["", "## Fit quality flags", "",
              "How many reported hands `extras.quality` flags (piano.rgb.quality: fingers_collapsed, "
              "keypoints_inconsistent, overlaps_hand), by what they are. A flag should be raised on the hands with "
              "bones partly or not on the hand, on false hands and on duplicates, and not on the others. "
              f"`{SIDE_FLAG}` is counted against the annotated sides instead (last two columns).", "",
              "| split | on the hand: flagged | partly: flagged | off the hand: flagged | not reviewed: flagged "
              "| false hands: flagged | duplicates: flagged | side wrong: flagged | side right: flagged |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name in rows:
        s, f = per_split[name], per_split[name]["flagged"]
        v = s["verdicts"]
        lines.append(f"| {name} | {_ratio(f['on_hand'], v['on_hand'])} | {_ratio(f['partly'], v['partly'])} | "
                     f"{_ratio(f['off_hand'], v['off_hand'])} | {_ratio(f['not_reviewed'], v['not_reviewed'])} | "
                     f"{_ratio(f['false'], s['false'])} | {_ratio(f['duplicate'], s['duplicate'])} | "
                     f"{_ratio(s['side_wrong_flagged'], s['side_checked'] - s['side_right'])} | "
                     f"{_ratio(s['side_right_flagged'], s['side_right'])} |")  # fmt: skip
    lines += ["", "## Found per tag", "", "A hand may carry several tags; `plain` is a hand without any.", "",
              "| tag | meaning | " + " | ".join(f"{n}: found / visible" for n in rows) + " |",
              "|---|---|" + "---:|" * len(rows)]  # fmt: skip
    for tag, meaning in TAGS.items():
        if any(per_split[n]["tag_visible"][tag] for n in rows):
            cells = " | ".join(_ratio(per_split[n]["tag_found"][tag], per_split[n]["tag_visible"][tag]) for n in rows)
            lines.append(f"| {tag} | {meaning} | {cells} |")
    everything = per_split[rows[-1]]
    lines += ["", "## Misses by failure class", "",
              "Each missed hand counted under each of its tags (all photos run).", "",
              "| tag | misses | photos (box) |", "|---|---:|---|"]  # fmt: skip
    by_tag: dict[str, list[str]] = {}
    for pid, j, tags in everything["misses"]:
        for t in tags:
            by_tag.setdefault(t, []).append(f"{pid} ({j})")
    for tag in TAGS:
        if tag in by_tag:
            lines.append(f"| {tag} | {len(by_tag[tag])} | {', '.join(by_tag[tag])} |")
    if everything["false_hands"]:
        lines += ["", "False hands (photo, reported hand): "
                  + ", ".join(f"{p} ({i})" for p, i in everything["false_hands"]) + "."]  # fmt: skip
    lines += ["", "## Per photo", "",
              "Boxes numbered from 0 in manifest order; per box the reported hand it matched (`-`: missed) and the "
              "verdict on its overlay.", "",
              "| photo | split | source | visible | reported | per box: hand, verdict | false / duplicate / ignored "
              "| s |",
              "|---|---|---|---:|---:|---|---:|---:|"]  # fmt: skip
    for p in manifest["photos"]:
        if p["id"] not in results:
            continue
        r = results[p["id"]]
        m = match_hands([np.asarray(c, dtype=float) for c in r["centres"]], [h["box"] for h in p["hands"]],
                        p.get("ignore", []))  # fmt: skip
        cells = []
        flags = r.get("flags") or [[] for _ in r["centres"]]
        for j, i in enumerate(m.hand_of_box):
            v = r["verdicts"].get(j)
            flag = f" [{', '.join(flags[i])}]" if i is not None and flags[i] else ""
            cells.append(f"{j}: -" if i is None else f"{j}: h{i} {r['sides'][i]}, {v or 'not reviewed'}{flag}")
        extra = f"{m.kind.count('false')} / {m.kind.count('duplicate')} / {m.kind.count('ignored')}"
        lines.append(f"| {p['id']} | {p['split']} | {p['repo']} | {len(p['hands'])} | {len(r['centres'])} | "
                     f"{'; '.join(cells) or 'no hand visible'} | {extra} | {r['seconds']:.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _draw(
    overlay: np.ndarray, photo: dict, centres: list[np.ndarray], kinds: list[str], sides: list[str]
) -> np.ndarray:
    """The overlay with the annotated boxes (green, numbered; ignore regions grey) and each reported hand's index,
    side and match at its keypoints' centre."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(overlay)
    d = ImageDraw.Draw(img)
    width = max(1, round(max(img.size) / 400))
    for j, h in enumerate(photo["hands"]):
        d.rectangle(h["box"], outline=(0, 255, 0), width=width)
        d.text((h["box"][0] + 3, h["box"][1] + 2), f"box {j}", fill=(0, 255, 0))
    for box in photo.get("ignore", []):
        d.rectangle(box, outline=(128, 128, 128), width=width)
    for i, (c, k, side) in enumerate(zip(centres, kinds, sides, strict=True)):
        colour = (255, 255, 0) if k == "found" else (255, 0, 255)
        d.text((float(c[0]) + 4, float(c[1]) + 4), f"h{i} {side} {k}", fill=colour)
    return np.asarray(img)


def run_photos(photos: list[dict], paths: list[Path], out_dir: Path, artifacts: Path) -> dict[str, dict]:
    from PIL import Image

    from piano.errors import NoHandFoundError
    from piano.model import PianoModel
    from piano.rgb import pipeline as rgb

    model = PianoModel.load()
    models = rgb.load_models(artifacts, intra_threads=1)
    ctx = rgb.RgbContext(model)
    image, exif = rgb.read_photo(paths[0])  # warm-up: the first call pays for onnxruntime's allocations
    with contextlib.suppress(NoHandFoundError):
        rgb.predict(image, models, model, exif=exif, context=ctx)
    results = {}
    for k, (p, path) in enumerate(zip(photos, paths, strict=True)):
        image, exif = rgb.read_photo(path)
        t0 = time.perf_counter()
        try:
            hands = rgb.predict(image, models, model, exif=exif, context=ctx)
        except NoHandFoundError:
            hands = []
        seconds = time.perf_counter() - t0
        centres = [np.asarray(h.extras["keypoints_2d_px"], dtype=float).mean(axis=0) for h in hands]
        m = match_hands(centres, [h["box"] for h in p["hands"]], p.get("ignore", []))
        overlay = rgb.draw_overlay(image, hands, model, ctx) if hands else image
        flags = [list(h.extras.get("quality", {}).get("flags", [])) for h in hands]
        Image.fromarray(_draw(overlay, p, centres, m.kind, [h.side for h in hands])).save(out_dir / f"{p['id']}.png")
        results[p["id"]] = {
            "centres": [c.tolist() for c in centres],
            "sides": [h.side for h in hands],
            "confidence": [float(h.confidence) for h in hands],
            "kind": m.kind,
            "box_of_hand": m.box_of_hand,
            "flags": flags,
            "overlay": overlay_digest(overlay),
            "seconds": seconds,
        }
        print(f"[{k + 1}/{len(photos)}] {p['id']}: {len(hands)} reported, {m.kind.count('found')} of "
              f"{len(p['hands'])} found, {seconds:.2f} s", file=sys.stderr, flush=True)  # fmt: skip
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", type=Path, help="folder holding the manifest's photos (by their file names)")
    parser.add_argument("--out", type=Path, help="folder for the overlays and results.json")
    parser.add_argument("--split", choices=("dev", "holdout", "all"), default="all")
    parser.add_argument("--manifest", type=Path, default=MANIFEST)
    parser.add_argument("--review", type=Path, default=REVIEW)
    parser.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "rgb")
    where = f"where the table goes (default: {TABLE.relative_to(ROOT)} for --split all, else OUT/rgb_wild.md)"
    parser.add_argument("--table", type=Path, default=None, help=where)
    parser.add_argument("--fetch-list", action="store_true", help="print each photo's source and exit")
    args = parser.parse_args(argv)
    manifest = load_manifest(args.manifest)
    photos = select(manifest, args.split)
    if args.fetch_list:
        for p in photos:
            print(f"{p['file']}\t{p['sha256']}\thttps://github.com/{p['repo']}/raw/{p['commit']}/{p['path']}")
        return 0
    if args.photos is None or args.out is None:
        parser.error("--photos and --out are required")
    paths = check_photos(photos, args.photos)
    args.out.mkdir(parents=True, exist_ok=True)
    import onnxruntime

    from model_export.machine import cpu_description

    meta = {"date": dt.date.today().isoformat(), "head": head_commit(), "code": code_revision(),
            "cpu": cpu_description(), "cores": os.cpu_count(), "python": platform.python_version(),
            "ort": onnxruntime.__version__, "load": os.getloadavg()[0]}  # fmt: skip
    results = run_photos(photos, paths, args.out, args.artifacts)
    verdicts, stale = load_review(args.review, meta["code"], {pid: r["overlay"] for pid, r in results.items()})
    for pid, r in results.items():
        r["verdicts"] = {}
        for i, j in enumerate(r["box_of_hand"]):
            v = verdicts.get((pid, j)) if j is not None else None
            if v is not None and int(v.get("hand", i)) == i:
                r["verdicts"][j] = v["verdict"]
    per_split = {name: score([p for p in photos if p["split"] == name], results, verdicts)
                 for name in SPLITS if any(p["split"] == name for p in photos)}  # fmt: skip
    per_split["all"] = score(photos, results, verdicts)
    (args.out / "results.json").write_text(json.dumps({"meta": meta, "photos": results}, indent=1))
    text = table(manifest, args.split, results, per_split, meta, stale)
    out_table = args.table or (TABLE if args.split == "all" else args.out / "rgb_wild.md")
    out_table.write_text(text)
    s = per_split["all"]
    print(f"found {s['found']}/{s['visible']}, false hands {s['false']}, duplicates {s['duplicate']}, "
          f"bones on the hand {s['verdicts']['on_hand']}/{s['found']} (not reviewed {s['verdicts']['not_reviewed']}), "
          f"p50 {statistics.median(s['seconds']):.2f} s; table: {out_table}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
