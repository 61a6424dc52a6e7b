#!/usr/bin/env bash
# Shared set-up for the quick start and the test command: a reusable venv in .venv with the
# package and its dependencies, and the Rust workspace built. Safe to run repeatedly: pip is
# skipped while pyproject.toml is unchanged since the last successful install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3}"
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "error: Python >= 3.11 is required ($PYTHON is $("$PYTHON" --version 2>&1))" >&2
    exit 1
fi
command -v cargo >/dev/null || { echo "error: cargo (Rust toolchain) not found on PATH" >&2; exit 1; }

# DAP_VENV: the venv to set up (default .venv). DAP_LATEST=1: the newest versions that
# pyproject.toml's ranges allow instead of requirements.lock (scripts/test.sh --latest).
VENV="${DAP_VENV:-.venv}"
LATEST="${DAP_LATEST:-0}"
if [ ! -x "$VENV/bin/python" ]; then
    echo "== creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.dap-installed"
want="$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)-latest=$LATEST"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    # The distribution was called "dap" before it became "dap-pose": drop a stale install.
    "$VENV/bin/python" -m pip uninstall --quiet --yes dap >/dev/null 2>&1 || true
    lock_for="$(sed -n 's/^# interpreter: //p' requirements.lock)"
    here="$("$VENV/bin/python" -c 'import platform, sys; print(f"{platform.python_implementation().lower()}{sys.version_info.major}.{sys.version_info.minor}-{sys.platform}-{platform.machine()}")')"
    if [ "$LATEST" = 1 ]; then
        echo "== installing the newest allowed versions into $VENV (not the lock)"
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        "$VENV/bin/python" -m pip install --quiet --upgrade -e ".[test]" "maturin>=1.9.4,<2"
    elif [ "$here" = "$lock_for" ]; then
        echo "== installing the locked dependencies (requirements.lock) into $VENV (torch is large: a few minutes)"
        "$VENV/bin/python" -m pip install --quiet --require-hashes --no-deps -r requirements.lock
        "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e .
    else
        echo "== warning: requirements.lock is for $lock_for, this interpreter is $here:" \
             "installing from pyproject.toml's ranges instead (versions may differ from the tested set)" >&2
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        "$VENV/bin/python" -m pip install --quiet -e ".[test]" "maturin>=1.9.4,<2"
    fi
    echo "$want" > "$stamp"
fi

echo "== building the Rust workspace"
# dap-py (the pyo3 bindings) is built by maturin below, with the extension-module feature;
# building it here as well would compile pyo3 a second time for nothing.
cargo build --release $([ "$LATEST" = 1 ] || echo --locked) --workspace --exclude dap-py --quiet

# Python bindings: rust/dap-py -> module `dap_runtime` in .venv (maturin develop, release,
# same target/ as cargo). Skipped while the Rust sources and manifests are unchanged since
# the last successful build and the module still imports.
rust_stamp="$VENV/.dap-runtime-built"
rust_want="$(find rust -type f \( -name '*.rs' -o -name 'Cargo.toml' -o -name 'pyproject.toml' \) -print0 \
    | sort -z | xargs -0 sha256sum | cat - Cargo.toml Cargo.lock | sha256sum | cut -d' ' -f1)"
if [ ! -f "$rust_stamp" ] || [ "$(cat "$rust_stamp")" != "$rust_want" ] \
    || ! "$VENV/bin/python" -c 'import dap_runtime' 2>/dev/null; then
    echo "== building the Python bindings (dap_runtime) into $VENV"
    if ! "$VENV/bin/python" -c 'import maturin' 2>/dev/null; then
        "$VENV/bin/python" -m pip install --quiet "maturin>=1.9.4,<2"
    fi
    log="$(mktemp)"
    if ! (cd rust/dap-py && VIRTUAL_ENV="$ROOT/$VENV" "$ROOT/$VENV/bin/maturin" develop --release $([ "$LATEST" = 1 ] || echo --locked)) >"$log" 2>&1; then
        tail -n 60 "$log" >&2
        rm -f "$log"
        echo "error: building the dap_runtime Python bindings failed" >&2
        exit 1
    fi
    rm -f "$log"
    "$VENV/bin/python" -c 'import dap_runtime' || { echo "error: dap_runtime does not import after the build" >&2; exit 1; }
    echo "$rust_want" > "$rust_stamp"
fi
