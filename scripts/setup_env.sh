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

if [ ! -x .venv/bin/python ]; then
    echo "== creating .venv"
    "$PYTHON" -m venv .venv
fi
stamp=".venv/.dap-installed"
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "== installing the dap package and its dependencies into .venv (torch is large: a few minutes)"
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".[test]"
    echo "$want" > "$stamp"
fi

echo "== building the Rust workspace"
# dap-py (the pyo3 bindings) is built by maturin below, with the extension-module feature;
# building it here as well would compile pyo3 a second time for nothing.
cargo build --release --workspace --exclude dap-py --quiet

# Python bindings: rust/dap-py -> module `dap_runtime` in .venv (maturin develop, release,
# same target/ as cargo). Skipped while the Rust sources and manifests are unchanged since
# the last successful build and the module still imports.
rust_stamp=".venv/.dap-runtime-built"
rust_want="$(find rust -type f \( -name '*.rs' -o -name 'Cargo.toml' -o -name 'pyproject.toml' \) -print0 \
    | sort -z | xargs -0 sha256sum | cat - Cargo.toml Cargo.lock | sha256sum | cut -d' ' -f1)"
if [ ! -f "$rust_stamp" ] || [ "$(cat "$rust_stamp")" != "$rust_want" ] \
    || ! .venv/bin/python -c 'import dap_runtime' 2>/dev/null; then
    echo "== building the Python bindings (dap_runtime) into .venv"
    if ! .venv/bin/python -c 'import maturin' 2>/dev/null; then
        .venv/bin/python -m pip install --quiet "maturin>=1.9.4,<2"
    fi
    log="$(mktemp)"
    if ! (cd rust/dap-py && VIRTUAL_ENV="$ROOT/.venv" "$ROOT/.venv/bin/maturin" develop --release) >"$log" 2>&1; then
        tail -n 60 "$log" >&2
        rm -f "$log"
        echo "error: building the dap_runtime Python bindings failed" >&2
        exit 1
    fi
    rm -f "$log"
    .venv/bin/python -c 'import dap_runtime' || { echo "error: dap_runtime does not import after the build" >&2; exit 1; }
    echo "$rust_want" > "$rust_stamp"
fi
