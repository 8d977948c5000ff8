#!/usr/bin/env bash
# Installs the project (and the system GL library MuJoCo's reference renderer needs) into
# .venv, then runs the test suite in POSA_TEST_WORKERS pytest-xdist workers (default 2, one per
# core of the CI machine; each test file stays in one worker, so its module fixtures are built
# once; 0 runs in this process). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! ldconfig -p | grep -q libOSMesa.so; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
fi
[ -d .venv ] || python3 -m venv .venv
. .venv/bin/activate
pip install -q --disable-pip-version-check -e ".[dev]"
exec python -m pytest -q -n "${POSA_TEST_WORKERS:-2}" --dist loadfile "$@"
