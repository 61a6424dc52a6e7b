#!/usr/bin/env bash
# Coverage-guided fuzzing of the runtime's readers (docs/RELIABILITY.md).
#
#   scripts/fuzz.sh [TARGET|all] [SECONDS]     default: all, 60 s per target
#
# TARGET: weights config mcap cdr mat image (rust/dap-runtime/fuzz/fuzz_targets; the same
# entry points as dap_runtime::fuzz_entry, which CI replays over the saved corpus).
# Installs cargo-fuzz from crates.io if it is missing. Runs on the stable toolchain with
# `-s none` (no sanitizer, so no nightly: libFuzzer's coverage and limits only). Limits per input: -rss_limit_mb=1024 (also the
# largest single allocation), -timeout=10 s. Seeds come from tests/fixtures and the saved
# corpus rust/dap-runtime/fuzz/corpus/TARGET; the run works in fuzz/corpus-work/TARGET (not
# committed) and at the end merges what adds coverage back into fuzz/corpus/TARGET. Crashes
# land in fuzz/artifacts/TARGET: minimise one with `cargo fuzz tmin -s none TARGET FILE`, add
# it to fuzz/corpus-regressions/TARGET/ (replayed by CI), fix, rerun.
# Runs under `nice -n 15`; FUZZ_JOBS (default 1) sets libFuzzer -jobs/-workers.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
FUZZ="$ROOT/rust/dap-runtime/fuzz"
TARGETS=(weights config mcap cdr mat image)
target="${1:-all}"
seconds="${2:-60}"
jobs="${FUZZ_JOBS:-1}"

if [[ "$target" != all ]] && [[ ! " ${TARGETS[*]} " =~ " $target " ]]; then
    echo "unknown target '$target' (targets: ${TARGETS[*]} or all)" >&2
    exit 2
fi
if ! [[ "$seconds" =~ ^[0-9]+$ ]] || (( seconds < 1 )); then
    echo "SECONDS must be a positive integer, got '$seconds'" >&2
    exit 2
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "== installing cargo-fuzz (cargo install cargo-fuzz --locked)"
    cargo install cargo-fuzz --locked
fi

# seeds from the fixtures (copied into the work corpus; the saved corpus is read in place)
seed() {
    local t="$1" work="$2"
    case "$t" in
        weights) cp "$ROOT"/tests/fixtures/model_tiny_*.safetensors "$work/" ;;
        config)
            cp "$ROOT"/models/*.json "$work/"
            ;;
        mcap) cp "$ROOT"/tests/fixtures/streams/*.mcap "$work/" ;;
        mat) cp "$ROOT"/tests/fixtures/streams/kitti/imus/*.mat "$work/" ;;
        image)
            # byte 0 selects the decoder (0 = PNG), see fuzz_entry::image
            for f in "$ROOT"/tests/fixtures/streams/kitti/sequences/*/image_2/000000.png; do
                { printf '\x00'; cat "$f"; } >"$work/png-$(basename "$(dirname "$(dirname "$f")")").bin"
            done
            ;;
        cdr) ;; # the saved corpus holds payloads taken from the fixture recordings
    esac
}

# -max_len per target: room for the seeds, small enough to keep mutations fast
max_len() {
    case "$1" in
        weights) echo 131072 ;;
        mcap) echo 65536 ;;
        config) echo 8192 ;;
        *) echo 16384 ;;
    esac
}

# largest input kept in the committed corpus (the work corpus keeps everything)
save_max() {
    case "$1" in
        weights) echo 16385 ;;
        mcap) echo 12289 ;;
        *) echo 8193 ;;
    esac
}

cd "$FUZZ"
run_one() {
    local t="$1"
    local work="$FUZZ/corpus-work/$t" saved="$FUZZ/corpus/$t"
    mkdir -p "$work" "$saved" "$FUZZ/artifacts/$t"
    seed "$t" "$work"
    echo "== fuzzing $t for $seconds s"
    nice -n 15 cargo fuzz run -s none --release "$t" "$work" "$saved" -- \
        -max_total_time="$seconds" -rss_limit_mb=1024 -malloc_limit_mb=1024 -timeout=10 \
        -max_len="$(max_len "$t")" -print_final_stats=1 $( ((jobs > 1)) && echo "-jobs=$jobs -workers=$jobs" ) \
        -artifact_prefix="$FUZZ/artifacts/$t/" 2>&1 | tee "$FUZZ/artifacts/$t/last-run.log" | grep -E '^(#[0-9]+.*(INITED|DONE|pulse)|stat::|==|SUMMARY|Done)' || true
    if compgen -G "$FUZZ/artifacts/$t/crash-*" >/dev/null || compgen -G "$FUZZ/artifacts/$t/oom-*" >/dev/null \
        || compgen -G "$FUZZ/artifacts/$t/timeout-*" >/dev/null; then
        echo "!! $t: crash/oom/timeout inputs in fuzz/artifacts/$t" >&2
        return 1
    fi
    # the saved (committed) corpus: a libFuzzer merge of the saved and the work corpus,
    # restricted to inputs under save_max bytes (and the hand-made seed-* files) so that the
    # repository stays small
    local pool="$FUZZ/corpus-work/.pool-$t" fresh="$FUZZ/corpus-work/.fresh-$t"
    rm -rf "$pool" "$fresh"
    mkdir -p "$pool" "$fresh"
    find "$saved" "$work" -maxdepth 1 -type f \( -size -"$(save_max "$t")"c -o -name 'seed-*' \) \
        -exec cp -n -t "$pool" {} + 2>/dev/null || true
    nice -n 15 "$FUZZ/target/x86_64-unknown-linux-gnu/release/$t" -merge=1 -max_len="$(max_len "$t")" \
        "$fresh" "$pool" >/dev/null 2>&1 && { rm -rf "$saved"; mv "$fresh" "$saved"; }
    rm -rf "$pool" "$fresh"
    echo "== $t: saved corpus $(find "$saved" -type f | wc -l) files, $(du -sh "$saved" | cut -f1)"
}

status=0
if [[ "$target" == all ]]; then
    for t in "${TARGETS[@]}"; do run_one "$t" || status=1; done
else
    run_one "$target" || status=1
fi
exit $status
