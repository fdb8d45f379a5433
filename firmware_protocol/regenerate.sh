#!/bin/sh
# Regenerate the C code of the EWB CAN protocol from the DBC (the single source of truth).
# Run from anywhere; uses the repo's virtualenv if present.
set -eu
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
"$PY" -m cantools generate_c_source --use-round firmware_protocol/ewb.dbc -o firmware_protocol/c
"$PY" -m firmware_protocol.gen_c_extras firmware_protocol/c
