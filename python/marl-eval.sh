#!/usr/bin/env bash
# Creates (or reuses) a venv with marl-eval, for the test that loads `marie-gpu export-marl-eval` output with it.
#
#   bash python/marl-eval.sh        # prints the interpreter; pass it as MARIE_MARL_EVAL_PYTHON
#
# Its own venv (MARIE_MARL_EVAL_VENV, default .venv-marl-eval at the repository root): marl-eval's pins clash
# with the bridge's, and it is installed with --no-deps over requirements-marl-eval.txt (see that file).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${MARIE_MARL_EVAL_VENV:-$(dirname "$here")/.venv-marl-eval}"
start=$(date +%s)
if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
fi
py="$venv/bin/python"
"$py" -m pip install --disable-pip-version-check -q -r "$here/requirements-marl-eval.txt"
"$py" -m pip install --disable-pip-version-check -q --no-deps id-marl-eval==0.0.4
"$py" -c "import marl_eval.utils.data_processing_utils" 
echo "marl-eval.sh: installed in $(( $(date +%s) - start )) s; MARIE_MARL_EVAL_PYTHON=$py"
