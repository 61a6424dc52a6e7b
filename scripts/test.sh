#!/usr/bin/env bash
# The whole test suite: pytest (Python + cross-language parity) and cargo test.
# Exits non-zero when either fails; both always run so one report shows everything.
# Runs on the locked dependency set (requirements.lock, Cargo.lock --locked).
#   --latest   the same suite on the newest versions the ranges allow: a separate venv
#              (.venv-latest) and `cargo update` on a copy of Cargo.lock that is put back
#              afterwards; not in CI, for seeing drift before users hit it.
# Other arguments go to pytest.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
LATEST=0
if [ "${1:-}" = "--latest" ]; then
    LATEST=1
    shift
fi
CARGO_LOCK=--locked
if [ "$LATEST" = 1 ]; then
    export DAP_VENV=.venv-latest DAP_LATEST=1
    saved_lock="$(mktemp)"
    cp Cargo.lock "$saved_lock"
    trap 'cp "$saved_lock" Cargo.lock; rm -f "$saved_lock"' EXIT
    cargo update --quiet || exit 1
    CARGO_LOCK=
fi
VENV="${DAP_VENV:-.venv}"
bash scripts/setup_env.sh || exit 1
if [ "$LATEST" = 1 ]; then
    echo "== newest allowed versions:"
    "$VENV/bin/python" -m pip list 2>/dev/null | grep -iE '^(torch|numpy|scipy|onnx|onnxruntime|opencv-python-headless|mcap|mcap-ros2-support|safetensors|matplotlib|hypothesis|pytest) '
fi

status=0
echo "== pytest"
"$VENV/bin/python" -m pytest -q "$@" || status=1
echo "== cargo test"
log="$(mktemp)"
# Tests that cannot run on this machine pass without running; each appends a line here
# (dap_runtime::test_support::skip) so the summary says which.
skips="$(mktemp)"
if DAP_TEST_SKIP_LOG="$skips" cargo test --release $CARGO_LOCK --workspace >"$log" 2>&1; then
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
