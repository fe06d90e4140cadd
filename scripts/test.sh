#!/usr/bin/env bash
# Set up everything the tests need and run them: bash scripts/test.sh [pytest args...]
# Installs system packages the end-to-end tests use (Orthanc PACS, Chromium, dicom3tools) when missing,
# builds the set-up artifacts, then runs pytest. Slow tests (training, big benchmarks) are excluded by
# default; run them with: bash scripts/test.sh -m slow
set -euo pipefail
cd "$(dirname "$0")/.."

wanted=(orthanc orthanc-dicomweb chromium chromium-driver dicom3tools)
command -v npm >/dev/null 2>&1 || wanted+=(nodejs npm)
need=()
for pkg in "${wanted[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
    # The Debian package starts an Orthanc service on the default ports; tests start their own.
    (service orthanc stop || true) >/dev/null 2>&1
  else
    echo "missing system packages (tests that need them will be skipped): ${need[*]}" >&2
  fi
fi

source scripts/setup.sh --dev
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy piano service
exec .venv/bin/python -m pytest "$@"
