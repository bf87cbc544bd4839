#!/usr/bin/env bash
# Run the test suite; pytest's exit 5 (no tests collected) is a failure, not green.
set -u
cd "$(dirname "$0")/.."
.venv/bin/python -m pytest -q -ra "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
