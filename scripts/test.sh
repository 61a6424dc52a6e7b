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
# Tests that cannot run on this machine pass without running; each appends a line here
# (dap_runtime::test_support::skip) so the summary says which.
skips="$(mktemp)"
if DAP_TEST_SKIP_LOG="$skips" cargo test --release --workspace >"$log" 2>&1; then
    grep -E '^test result' "$log"
else
    status=1
    tail -n 150 "$log"
fi
nskip=$(( $(wc -l <"$skips") ))
if [ "$nskip" -gt 0 ]; then
    echo "cargo test: $nskip hardware-dependent tests skipped"
    sort "$skips"
else
    echo "cargo test: no hardware-dependent test skipped"
fi
rm -f "$log" "$skips"
exit $status
