#!/usr/bin/env bash
# Rewrites requirements.lock: every package of an environment built from the requirements
# files alone, pinned. Run it after changing requirements*.txt, from the repository root:
#   tools/lock.sh            (~1.5 min here; builds a throw-away venv in a temp folder)
# `.ci/run` checks that the environment it built equals the lock (tools/lock.sh --check).
set -euo pipefail
cd "$(dirname "$0")/.."
freeze() {  # the environment's packages, pinned, as the lock lists them (torch's +cpu dropped;
  # not the project itself, which ./run installs editable from pyproject.toml)
  "$1" -m pip freeze --disable-pip-version-check --exclude-editable \
    | sed -E 's/^(torch==[^+]+)\+.*/\1/' | sort -f
}
reqs=(-r requirements.txt)
[ -f requirements-cluster.txt ] && reqs+=(-r requirements-cluster.txt)
[ -f requirements-extras.txt ] && reqs+=(-r requirements-extras.txt)
if [ "${1:-}" = "--check" ]; then
  if ! diff <(grep -v '^#' requirements.lock | sort -f) <(freeze .venv/bin/python); then
    echo "error: .venv differs from requirements.lock (< lock, > installed): run tools/lock.sh" \
         "after changing a requirements file, and commit the lock" >&2
    exit 1
  fi
  echo "environment matches requirements.lock"
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3.11 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install --quiet --disable-pip-version-check "${reqs[@]}"
{
  echo "# Every package of the environment, pinned: written by tools/lock.sh from"
  echo "# ${reqs[*]}; ./run installs requirements.txt under it (-c) and .ci/run checks it."
  freeze "$tmp/venv/bin/python"
} > requirements.lock
echo "wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
