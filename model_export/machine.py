"""The machine and the code a measurement ran on, for the reports: timings, and the outcome of fits that can end
in another local minimum after floating-point differences, depend on the CPU's vector extensions (AVX2 vs
AVX-512 builds of numpy's and onnxruntime's kernels)."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path


def git_revision(checkout: Path, paths: tuple[str, ...] = (), *, untracked: bool = True) -> str:
    """The last commit of ``checkout`` touching ``paths`` (all: HEAD), full hash, ``+dirty`` with uncommitted
    changes there (new untracked files included unless ``untracked`` is False); ``unknown`` outside git."""
    status = ["git", "status", "--porcelain", *([] if untracked else ["--untracked-files=no"]), "--", *paths]
    try:
        rev = subprocess.run(["git", "log", "-1", "--format=%H", "--", *paths], cwd=checkout, check=True,
                             capture_output=True, text=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(status, cwd=checkout, check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return (rev or "unknown") + ("+dirty" if dirty else "")


def cpu_description() -> str:
    """``"<arch> <CPU model>, <widest vector extension>"``, e.g. ``"x86_64 AMD EPYC, AVX2"``."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), "?")
    flags = set(next((line.split(":", 1)[1].split() for line in info if line.startswith("flags")), []))
    vector = next((name for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX")) if flag in flags),
                  "no AVX")  # fmt: skip
    return f"{platform.machine()} {model}, {vector}"
