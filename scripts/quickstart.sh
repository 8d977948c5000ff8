#!/usr/bin/env bash
# Installs the project into .venv and runs the whole chain on the CPU default
# (configs/quickstart.py): MJX demos -> RLDS -> training -> orbax checkpoint -> evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .venv ] || python3 -m venv .venv
. .venv/bin/activate
pip install -q --disable-pip-version-check -e .
exec python -m posa_jax.quickstart --config configs/quickstart.py --workdir runs/quickstart "$@"
