"""The list of error codes in docs/service.md is the list of codes the service sends, each with its status.

The codes are collected from the source (every ``ServiceError``, the shorthands ``bad_request`` / ``too_large`` /
``unprocessable`` / ``model_unavailable``, the raw refusals of the HTTP layer, the exception handlers, and every
library error the service's decoders and pipelines raise, mapped through :func:`service.errors.from_piano_error`),
so a code added without documenting it, or documented with the wrong status, fails here.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from piano import errors as piano_errors
from service.errors import _HTTP_CODES, from_piano_error

ROOT = Path(__file__).resolve().parents[2]
SHORTHANDS = {"bad_request": 400, "too_large": 413, "unprocessable": 422}
# Library modules whose errors reach a client: what the decoders and pipelines call.
LIBRARY_MODULES = (
    "io/volume", "io/dicom", "io/dicom_seg", "io/dicom_sr", "io/seg_nrrd", "mri/pipeline", "rgb/pipeline",
    "rgb/detect", "rgb/lift", "rgb/camera",
)  # fmt: skip
# Library codes those modules raise only on paths the service does not take.
UNREACHABLE = {("not_found", 422)}  # Volume.from_nifti on a missing path: the service passes the bytes
# Raised by Starlette itself for requests no route takes, answered by the service's handler.
ROUTER_STATUSES = (404, 405)


def _literal(node: ast.AST) -> object:
    return node.value if isinstance(node, ast.Constant) else None


def _name(call: ast.Call) -> str:
    func = call.func
    return func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""


def _library_status(class_name: str, code: str) -> int:
    return from_piano_error(getattr(piano_errors, class_name)("x", code=code)).status


def _codes_in(path: Path, *, service: bool) -> dict[str, set[int]]:
    found: dict[str, set[int]] = {}

    def add(code: object, status: object) -> None:
        if isinstance(code, str) and isinstance(status, int):
            found.setdefault(code, set()).add(status)

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            name, args = _name(node), node.args
            keywords = {k.arg: k.value for k in node.keywords}
            if name == "_refuse" and args:  # piano.io.dicom's InvalidInputError shorthand
                add(_literal(args[0]), _library_status("InvalidInputError", str(_literal(args[0]))))
            elif hasattr(piano_errors, name) and name.endswith("Error") and name != "ServiceError":
                code = _literal(keywords["code"]) if "code" in keywords else getattr(piano_errors, name).code
                if isinstance(code, str):
                    add(code, _library_status(name, code))
            if not service:
                continue
            if name == "ServiceError" and len(args) >= 2:
                add(_literal(args[1]), _literal(args[0]))
            elif name in SHORTHANDS and args:
                add(_literal(args[0]), SHORTHANDS[name])
            elif name == "model_unavailable":
                add("model_unavailable", 503)
            elif name in ("_reject", "_answer_and_close"):
                offset = 1 if name == "_reject" else 0
                add(_literal(args[offset + 1]), _literal(args[offset]))
            elif name == "JSONResponse" and args and isinstance(args[0], ast.Call) and _name(args[0]) == "error_body":
                add(_literal(args[0].args[0]), _literal(keywords.get("status_code")))
        elif service and isinstance(node, ast.Dict):
            entries = {_literal(k): v for k, v in zip(node.keys, node.values, strict=True) if k is not None}
            if "error" in entries and "http_status" in entries:
                add(_literal(entries["error"]), _literal(entries["http_status"]))
    return found


def sent_codes() -> dict[str, set[int]]:
    """Every error code the service can answer, with its status(es)."""
    codes: dict[str, set[int]] = {}
    paths = [(p, True) for p in sorted((ROOT / "service").rglob("*.py"))]
    paths += [(ROOT / "piano" / f"{m}.py", False) for m in LIBRARY_MODULES]
    for path, service in paths:
        for code, statuses in _codes_in(path, service=service).items():
            codes.setdefault(code, set()).update(s for s in statuses if (code, s) not in UNREACHABLE)
    for status in ROUTER_STATUSES:
        codes.setdefault(_HTTP_CODES[status], set()).add(status)
    codes.setdefault("validation_error", set()).add(422)  # FastAPI's request validation, our handler
    codes.setdefault("internal_error", set()).add(500)  # the handler of unexpected exceptions
    return codes


def readme_codes() -> dict[str, set[int]]:
    """The error list of docs/service.md: items ``- NNN what: `code`, `code`, ...`` (continued on indented lines) in the
    service section."""
    text = (ROOT / "docs" / "service.md").read_text()
    section = text.split("## Service (HTTP API)", 1)[1].split("\n## ", 1)[0]
    codes: dict[str, set[int]] = {}
    for status, rest in re.findall(r"^- (\d{3})\b[^:`\n]*:(.*\n(?:  .*\n)*)", section, flags=re.MULTILINE):
        for code in re.findall(r"`([a-z0-9_]+)`", rest):
            codes.setdefault(code, set()).add(int(status))
    return codes


def test_readme_lists_every_code_the_service_sends():
    sent, documented = sent_codes(), readme_codes()
    assert len(sent) > 40  # the scan found the codes at all
    missing = {code: sorted(s) for code, s in sent.items() if not s <= documented.get(code, set())}
    assert not missing, f"sent but not in docs/service.md (code: statuses): {missing}"
    invented = {code: sorted(s) for code, s in documented.items() if not s <= sent.get(code, set())}
    assert not invented, f"in docs/service.md but never sent with that status: {invented}"
