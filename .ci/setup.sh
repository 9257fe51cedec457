#!/usr/bin/env bash
# One-step, idempotent setup on a fresh Debian machine (as root):
# system packages, a venv in .venv, torch 2.13.0 (CPU build), insconv[dev] editable with the
# dependency versions of constraints.txt.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in libusb-1.0-0 sweethome3d-furniture; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "[setup] apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.insconv-setup-$(cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)
if [ ! -f "$stamp" ]; then
    echo "[setup] pip install torch==2.13.0 and insconv[dev]"
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q torch==2.13.0
    .venv/bin/python -m pip install -q -c constraints.txt -e '.[dev]'
    rm -f .venv/.insconv-setup-*
    touch "$stamp"
fi
