//! Replays the fuzz corpus (rust/dap-runtime/fuzz/corpus/TARGET, minimised by
//! scripts/fuzz.sh) and the regression inputs (fuzz/corpus-regressions/TARGET, one file per
//! crash found and fixed) through the fuzz targets' own entry points, on stable and without
//! libFuzzer: every input must return (an error is fine), none may panic. Runs in seconds.

use std::path::{Path, PathBuf};
use std::time::Instant;

use dap_runtime::fuzz_entry;

fn fuzz_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect(),
        Err(_) => Vec::new(),
    };
    out.sort();
    out
}

fn replay(kind: &str) -> usize {
    let mut n = 0;
    for target in fuzz_entry::TARGETS {
        let start = Instant::now();
        let inputs = files(&fuzz_dir().join(kind).join(target));
        for path in &inputs {
            let data = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            // a panic here names the input in the test output
            println!("{}", path.display());
            assert!(fuzz_entry::run(target, &data));
        }
        println!("{kind}/{target}: {} inputs in {:.2} s", inputs.len(), start.elapsed().as_secs_f64());
        n += inputs.len();
    }
    n
}

#[test]
fn saved_corpus_replays_without_panics() {
    let n = replay("corpus");
    assert!(n >= 20, "the saved corpus has only {n} inputs: is rust/dap-runtime/fuzz/corpus checked out?");
}

#[test]
fn regression_inputs_replay_without_panics() {
    let n = replay("corpus-regressions");
    assert!(n >= 1, "no regression inputs under rust/dap-runtime/fuzz/corpus-regressions");
}

#[test]
fn unknown_target_is_refused() {
    assert!(!fuzz_entry::run("nope", b""));
}
