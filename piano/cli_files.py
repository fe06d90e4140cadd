"""What the per-file subcommands (``piano mri``, ``piano rgb``) share: folders expanded to their files, a
progress bar over the files, one ``summary.json`` in the output folder and the exit status."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable
from pathlib import Path


def add_file_command(
    subparsers: argparse._SubParsersAction, name: str, help: str, description: str, inputs_help: str
) -> argparse.ArgumentParser:
    """A subcommand over input files with the shared arguments: ``inputs...``, ``--out``, ``--side``, ``--model``."""
    p = subparsers.add_parser(
        name, help=help, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("inputs", nargs="+", type=Path, help=inputs_help)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--side", choices=["auto", "left", "right"], default="auto")
    p.add_argument("--model", type=Path, default=None, help="PIANO model file (default: $PIANO_MODEL / cache)")
    return p


def expand_inputs(inputs: Iterable[Path], suffixes: tuple[str, ...]) -> list[Path]:
    """Files as given, and each folder's files whose names end with one of ``suffixes`` (case-insensitive)."""
    files: list[Path] = []
    for path in inputs:
        if path.is_dir():
            files += sorted(p for p in path.iterdir() if p.name.lower().endswith(suffixes))
        else:
            files.append(path)
    return files


def run_over_files(files: list[Path], process: Callable[[Path], dict], out: Path, desc: str) -> int:
    """Call ``process(path)`` (a record with ``"error"`` when the input gave no hand) for each file.

    A :class:`piano.errors.PianoError` (unreadable input) is recorded and the next file goes on. Prints one
    line per file without a result, writes ``out/summary.json`` (each record without its ``hands``, replaced by
    their count) and returns 1 when some file gave no result, else 0.
    """
    from tqdm import tqdm

    from piano.errors import PianoError

    failures = 0
    summary = []
    for path in tqdm(files, desc=desc, unit="file"):
        try:
            record = process(path)
        except PianoError as exc:
            record = {"input": str(path), "error": exc.code, "detail": exc.message}
        if "error" in record:
            failures += 1
            tqdm.write(f"{path}: {record['error']}: {record['detail']}", file=sys.stderr)
        entry = {k: v for k, v in record.items() if k != "hands"}
        if "hands" in record:
            entry["hands"] = len(record["hands"])
        summary.append(entry)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return 1 if failures else 0
