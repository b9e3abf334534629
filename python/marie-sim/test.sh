#!/usr/bin/env bash
# Builds the marie-sim wheel into PYTHON's environment and runs its tests there (CI runs this).
#
#   bash python/marie-sim/test.sh [PYTHON]      (default: .venv-bridge/bin/python; needs maturin and pytest)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
py="${1:-$here/../../.venv-bridge/bin/python}"
start=$(date +%s)
wheels="$(mktemp -d)"
trap 'rm -rf "$wheels"' EXIT
"$py" -m maturin build --release --quiet --manifest-path "$here/Cargo.toml" -o "$wheels" --interpreter "$py"
"$py" -m pip install --disable-pip-version-check -q --force-reinstall --no-deps "$wheels"/marie_sim-*.whl
built=$(date +%s)
# From outside the source tree, so the tests import the installed wheel, not marie_sim/ beside them.
cd "$wheels"
set +e
"$py" -m pytest -q -p no:cacheprovider "$here/tests"
rc=$?
set -e
if [[ $rc -eq 5 ]]; then
    echo "marie-sim: pytest collected no tests in $here/tests; that is a broken test setup, not a pass" >&2
    exit 1
fi
echo "marie-sim: wheel built and installed in $((built - start)) s, tests in $(( $(date +%s) - built )) s (pytest exit $rc)"
exit $rc
