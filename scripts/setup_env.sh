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
cargo build --release --workspace --quiet
