"""The whole MRI training recipe as one command: ``python -m model_export.mri.pipeline``.

From a fresh clone (with ``PIANO_MODEL`` set) it generates the synthetic data, trains the encoder with the
committed models' schedule, refits its read-outs, calibrates the no-hand threshold, trains the bone net on the
generator's training ranges and fine-tunes it on every contrast family, and at 1 mm as the fine bone net the
labels come from (:mod:`piano.mri.labels`), trains the finger pose net on the bone net's maps (the bone fit's
start, :mod:`piano.mri.fingerpose`), calibrates the bone fit's trust limit,
exports everything to ``models/mri`` and writes the evaluation table (``benchmarks/results/mri_eval.md``). On
this project's 2-core machine that is about 7 hours of one CPU thread (the encoder 3 h 45 min, the bone net an
hour, its fine-tuning 20 minutes, the fine bone net 35 minutes and the finger pose net 40 minutes on two threads
after 25 minutes of examples, data generation beside them).

Each stage is one of the modules' own commands (listed by ``--dry-run``), run as a subprocess; finished stages
are recorded in ``artifacts/mri/pipeline.json`` and skipped when the command is run again, so a stopped run
goes on from the stage it was in (training stages after the first continue from their checkpoints).

The limits calibrated here are written into the models' manifests, where the service, ``piano mri`` and the
evaluation read them (:meth:`piano.mri.MriTrust.from_manifests`); :mod:`piano.mri` keeps the committed models'
values as reviewed defaults, and the last step says which of them differ for the new models.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from piano.mri import pipeline as mri

RUN = "artifacts/mri/run"
BONENET_RUN = "artifacts/mri/bonenet"
EXPORT = "models/mri"

# (name, module, arguments): the commands the committed models were made with, in order.
STAGES: tuple[tuple[str, str, str], ...] = (
    ("encoder-5000", "model_export.mri.train", f"--out {RUN} --steps 5000"),
    ("encoder-9000", "model_export.mri.train", f"--out {RUN} --resume --steps 9000"),
    ("encoder-12000", "model_export.mri.train", f"--out {RUN} --resume --items 5248 --steps 12000"),
    ("encoder-20000", "model_export.mri.train", f"--out {RUN} --resume --items 16384 --steps 20000"),
    ("encoder-26000", "model_export.mri.train", f"--out {RUN} --resume --items 16384 --steps 26000"),
    ("encoder-34000", "model_export.mri.train", f"--out {RUN} --resume --items 24576 --steps 34000 --ramp 1.1"),
    ("read-outs", "model_export.mri.presence", f"--checkpoint {RUN}/final.pt --export {EXPORT}"),
    ("no-hand-calibration", "model_export.mri.evaluate", "--calibrate"),
    ("bonenet", "model_export.mri.bonenet", f"--out {BONENET_RUN} --steps 3000 --width 8 --export {EXPORT}"),
    ("bonenet-full", "model_export.mri.bonenet",
     f"--init {EXPORT}/bonenet.onnx --ranges full --steps 2000 --lr 5e-4 --out {BONENET_RUN}-full --val-every 250 "
     f"--export {EXPORT}"),
    ("bonenet-fine", "model_export.mri.bonenet",
     f"--init {EXPORT}/bonenet.onnx --ranges full --spacing 1.0 --centre bone --jitter 8 --steps 3000 --lr 3e-4 "
     f"--clip-grad 1.0 --out {BONENET_RUN}-fine --val-every 250 --val-samples 12 --name bonenet_fine "
     f"--export {EXPORT}"),
    ("finger-pose", "model_export.mri.fingerpose",
     f"--cache artifacts/mri/fingerpose --scans 2000 --epochs 2.2 --threads 2 --resume --export {EXPORT}"),
    ("bone-calibration", "model_export.mri.evaluate", "--calibrate-bones 32"),
    ("evaluation", "model_export.mri.evaluate", f"--n 64 --run-dir {RUN}"),
)  # fmt: skip


def stage_command(module: str, arguments: str) -> list[str]:
    return [sys.executable, "-m", module, *arguments.split()]


def load_state(path: Path) -> list[str]:
    """The names of the stages finished so far."""
    return list(json.loads(path.read_text())["done"]) if path.is_file() else []


def calibration_differences(export: Path) -> list[str]:
    """Where the new models' calibrated limits differ from the constants :mod:`piano.mri` uses."""
    out = []
    encoder = export / "manifest.json"
    if encoder.is_file():
        fit_rms = json.loads(encoder.read_text()).get("no_hand_calibration", {}).get("fit_rms_plausible_mm")
        if fit_rms is not None and tuple(fit_rms) != tuple(mri.FIT_RMS_PLAUSIBLE_MM):
            out.append(f"piano.mri.pipeline.FIT_RMS_PLAUSIBLE_MM = {tuple(fit_rms)} (now {mri.FIT_RMS_PLAUSIBLE_MM})")
    bonenet = export / "bonenet.json"
    if bonenet.is_file():
        calibration = json.loads(bonenet.read_text()).get("surface_calibration", {})
        for key, name in (
            ("bone_surface_max_mm", "BONE_SURFACE_MAX_MM"),
            ("finger_surface_trust_mm", "FINGER_SURFACE_TRUST_MM"),
            ("joint_sigma_edges_mm", "JOINT_SIGMA_EDGES_MM"),
            ("joint_sigma_mm", "JOINT_SIGMA_MM"),
            ("encoder_joint_sigma_mm", "ENCODER_JOINT_SIGMA_MM"),
        ):
            limit, now = calibration.get(key), getattr(mri, name)
            limit = tuple(limit) if isinstance(limit, list) else limit
            if limit is not None and limit != now:
                out.append(f"piano.mri.pipeline.{name} = {limit} (now {now})")
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_export.mri.pipeline", description=__doc__.split("\n")[0])
    parser.add_argument("--state", type=Path, default=Path("artifacts/mri/pipeline.json"))
    parser.add_argument("--dry-run", action="store_true", help="print the stages and which are done, run nothing")
    args = parser.parse_args(argv)
    done = load_state(args.state)
    for name, module, arguments in STAGES:
        command = stage_command(module, arguments)
        if args.dry_run or name in done:
            print(f"[{'done' if name in done else 'todo'}] {name}: python -m {module} {arguments}")
            continue
        print(f"== {name}: python -m {module} {arguments}", flush=True)
        if subprocess.run(command).returncode != 0:
            raise SystemExit(f"stage {name} failed; run the pipeline again to retry it")
        done.append(name)
        args.state.parent.mkdir(parents=True, exist_ok=True)
        args.state.write_text(json.dumps({"done": done}, indent=1) + "\n")
    if not args.dry_run:
        for line in calibration_differences(Path(EXPORT)) or ["calibrated limits: as piano.mri has them"]:
            print(line)


if __name__ == "__main__":
    main()
