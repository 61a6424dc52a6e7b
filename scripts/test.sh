#!/usr/bin/env bash
# The whole test suite: pytest (Python + cross-language parity) and cargo test.
# Exits non-zero when either fails; both always run so one report shows everything.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup_env.sh || exit 1

status=0
echo "== pytest"
.venv/bin/python -m pytest -q "$@" || status=1
echo "== cargo test"
log="$(mktemp)"
if cargo test --release --workspace >"$log" 2>&1; then
    grep -E '^test result' "$log"
else
    status=1
    tail -n 150 "$log"
fi
rm -f "$log"
exit $status
