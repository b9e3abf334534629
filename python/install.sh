#!/usr/bin/env bash
# Creates (or reuses) the bridge's venv and installs one adapter's pinned packages into it.
#
#   bash python/install.sh [mpe|mamujoco|smax|smac|ci|all]     (default: ci)
#
#   mpe       PettingZoo + mpe2                       requirements-mpe.txt
#   mamujoco  gymnasium-robotics + mujoco (+ mpe)     requirements-mamujoco.txt
#   smax      JaxMARL SMAX (jax, ~1 GB)               requirements-smax.txt
#   smac      oxwhirl SMAC (needs StarCraft II separately)   requirements-smac.txt
#   ci        what CI tests: mpe + mamujoco, and maturin, pytest, tensorboard   requirements-ci.txt
#
# Environment: MARIE_VENV (default: .venv-bridge at the repository root), PYTHON (interpreter used to create
# the venv, default python3.11 if present, else python3). Prints the interpreter to pass as --python.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(dirname "$here")"
target="${1:-ci}"
venv="${MARIE_VENV:-$root/.venv-bridge}"
if [[ -z "${PYTHON:-}" ]]; then
    if command -v python3.11 >/dev/null 2>&1; then PYTHON=python3.11; else PYTHON=python3; fi
fi

# reqs: the pinned sets verified here; extras: the bridge package's own (python/marie_bridge/pyproject.toml).
case "$target" in
    mpe) reqs=(requirements-mpe.txt); extras=mpe ;;
    mamujoco) reqs=(requirements-mamujoco.txt); extras=mamujoco ;;
    ci) reqs=(requirements-mamujoco.txt requirements-ci.txt); extras=mamujoco ;;
    smax) reqs=(requirements-smax.txt); extras=smax ;;
    smac) reqs=(requirements-smac.txt); extras=smac ;;
    all) reqs=(requirements-mamujoco.txt requirements-smax.txt requirements-smac.txt); extras=mamujoco,smax,smac ;;
    *) echo "usage: $0 [mpe|mamujoco|smax|smac|ci|all]" >&2; exit 2 ;;
esac

start=$(date +%s)
if [[ ! -x "$venv/bin/python" ]]; then
    echo "install.sh: creating venv $venv with $($PYTHON --version 2>&1)"
    "$PYTHON" -m venv "$venv"
fi
py="$venv/bin/python"
args=()
for r in "${reqs[@]}"; do args+=(-r "$here/$r"); done
# One resolve: the pins and the bridge package with its extras (installed, so marie-gpu finds it through the
# interpreter alone; a source checkout still puts python/ first on PYTHONPATH).
"$py" -m pip install --disable-pip-version-check -q "${args[@]}" "$here/marie_bridge[$extras]"
rm -rf "$here/marie_bridge/build" "$here"/marie_bridge/*.egg-info
# Smoke test: the installed bridge package imports (from outside the source tree) and the adapters' packages load.
"$py" -I - "$target" <<'PYEOF'
import sys
target = sys.argv[1]
import marie_bridge.server  # noqa: F401
mods = {"mpe": ["mpe2.simple_spread_v3"], "mamujoco": ["mpe2.simple_spread_v3", "gymnasium_robotics"],
        "ci": ["mpe2.simple_spread_v3", "gymnasium_robotics"], "smax": ["jaxmarl"], "smac": ["smac.env"],
        "all": ["mpe2.simple_spread_v3", "gymnasium_robotics", "jaxmarl", "smac.env"]}[target]
import importlib
for m in mods:
    importlib.import_module(m)
print("install.sh: imports ok:", ", ".join(mods))
PYEOF
echo "install.sh: $target installed in $(( $(date +%s) - start )) s; use --python $py (or MARIE_PYTHON=$py)"
