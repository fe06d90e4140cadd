"""The container recipe (docker/Dockerfile, docker/compose.yaml) without a docker daemon.

The runtime stage's steps run in a clean virtual environment: the wheel built as the builder builds it, installed
with the runtime dependencies only, the stage's own import check (no torch), then ``piano-serve`` with the
stage's environment (its paths mapped onto this checkout, the model file mounted as ``PIANO_MODEL`` says) until
the stage's HEALTHCHECK command passes. The compose file is checked against the settings it sets.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "docker" / "Dockerfile"


def _instructions(stage: str) -> list[tuple[str, str]]:
    """(instruction, arguments) of one stage of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out, current = [], None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        if word == "FROM":
            current = rest.split(" AS ")[-1].strip()
        elif current == stage:
            out.append((word, " ".join(rest.split())))
    return out


def _env(stage: str) -> dict[str, str]:
    env = {}
    for word, rest in _instructions(stage):
        if word == "ENV":
            env.update(dict(pair.split("=", 1) for pair in shlex.split(rest)))
    return env


def test_image_holds_nothing_of_the_model_file():
    """The model file is mounted at run time, never copied or baked in (a pushed image must not carry it)."""
    text = DOCKERFILE.read_text()
    assert "PIANO_RIGHT_dict" not in "".join(a for w, a in _instructions("runtime") + _instructions("builder")
                                             if w in ("COPY", "RUN", "ADD"))  # fmt: skip
    assert "piano_layer.onnx" not in text and "export-layer" not in text  # the layer ONNX embeds the template
    assert "torch" not in " ".join(a for w, a in _instructions("builder") if w == "RUN")
    assert _env("runtime")["PIANO_MODEL"].startswith("/models/")
    health = [a for w, a in _instructions("runtime") if w == "HEALTHCHECK"]
    assert len(health) == 1 and "/readyz" in health[0]


def test_runtime_stage_in_a_clean_venv(tmp_path):
    """Stage 2's steps, for real: wheel, runtime-only install, its import check, the service up and healthy."""
    model = os.environ.get("PIANO_MODEL")
    if not model or not Path(model).is_file():
        pytest.skip("PIANO_MODEL does not name the model file")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    wheels = tmp_path / "wheels"
    subprocess.run([python, "-m", "pip", "wheel", "-q", "--no-deps", "--wheel-dir", wheels, ROOT], check=True)
    runs = [a for w, a in _instructions("runtime") if w == "RUN" and a.startswith("pip install")]
    assert runs == ["pip install /wheels/*.whl && rm -rf /wheels && python -c \"import service.app, sys; "
                    "sys.exit('torch' in sys.modules)\""]  # fmt: skip
    subprocess.run([python, "-m", "pip", "install", "-q", *wheels.glob("*.whl")], check=True)
    check = shlex.split(runs[0].split("&&")[-1])
    subprocess.run([python, *check[1:]], check=True, cwd=tmp_path)  # the stage's own check: no torch
    mapped = {"/app/": f"{ROOT}/", "/var/lib/piano": f"{tmp_path}/var"}
    env = dict(os.environ)
    for key, value in _env("runtime").items():
        for prefix, here in mapped.items():
            value = value.replace(prefix, here)
        env[key] = value
    env["PIANO_SERVE_HOST"], env["PIANO_SERVE_PORT"] = "127.0.0.1", "18431"
    env["PATH"] = f"{venv / 'bin'}:{env['PATH']}"
    # Nothing mounted at /models: the entry point takes the copy in the volume's cache (as PIANO_FETCH_MODEL=1
    # leaves it there; here a link to the test's model file, no network).
    assert env["PIANO_MODEL"] == "/models/PIANO_RIGHT_dict.pkl" and not Path(env["PIANO_MODEL"]).exists()
    cached = Path(env["XDG_CACHE_HOME"]) / "piano" / "PIANO_RIGHT_dict.pkl"
    cached.parent.mkdir(parents=True)
    cached.symlink_to(model)
    entrypoint = next(json.loads(a) for w, a in _instructions("runtime") if w == "ENTRYPOINT")
    assert entrypoint == ["piano-entrypoint"]
    log = (tmp_path / "serve.log").open("wb")
    server = subprocess.Popen(["sh", ROOT / "docker" / "entrypoint.sh", "piano-serve"], env=env, cwd=tmp_path,
                              stdout=log, stderr=log)  # fmt: skip
    health = next(a for w, a in _instructions("runtime") if w == "HEALTHCHECK").split(" CMD ", 1)[1]
    probe = shlex.split(health.replace("127.0.0.1:8000", "127.0.0.1:18431"))
    try:
        deadline = time.monotonic() + 240
        while True:
            if subprocess.run([python, *probe[1:]], capture_output=True).returncode == 0:
                break
            assert server.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            assert time.monotonic() < deadline, (tmp_path / "serve.log").read_text()[-3000:]
            time.sleep(2)
    finally:
        server.terminate()
        server.wait(timeout=60)


def test_compose_sets_only_real_settings(monkeypatch):
    """Every PIANO_PACS_* / PIANO_SERVE_* variable of the compose demo is a setting the programs read."""
    from service.config import Settings
    from service.pacs.config import PacsSettings

    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"orthanc", "piano-serve", "piano-pacs"} <= set(services)
    known = {f"PIANO_PACS_{k.upper()}" for k in PacsSettings.model_fields}
    known |= {f"PIANO_SERVE_{k.upper()}" for k in Settings.model_fields}
    for name, service in services.items():
        for key in service.get("environment", {}):
            assert key in known, f"{name}: {key} is not a setting"
    for key, value in services["piano-pacs"]["environment"].items():
        monkeypatch.setenv(key, value)
    pacs = PacsSettings(_env_file=None)  # read as the bridge reads them
    assert pacs.dicomweb_url.startswith("http://orthanc:8042") and pacs.service_url == "http://piano-serve:8000"
    assert any(v.endswith(":/models:ro") for v in services["piano-serve"]["volumes"])  # the model file, mounted


def test_entrypoint_says_what_to_do_without_a_model(tmp_path):
    env = {"PATH": os.environ["PATH"], "PIANO_MODEL": str(tmp_path / "none.pkl"), "XDG_CACHE_HOME": str(tmp_path)}
    done = subprocess.run(["sh", ROOT / "docker" / "entrypoint.sh", "true"], env=env, capture_output=True, text=True)
    assert done.returncode == 2
    assert "/models" in done.stderr and "PIANO_FETCH_MODEL=1" in done.stderr and "reyuwei/PIANO_model" in done.stderr
