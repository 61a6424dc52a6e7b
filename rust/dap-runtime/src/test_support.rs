//! Helpers for the crate's own tests (unit and integration tests); not part of the API.

use std::io::Write;
use std::path::Path;

/// Names a file that collects one line per skipped test; scripts/test.sh sets it and
/// reports the lines, so a skip is visible in the suite's summary.
pub const SKIP_LOG_ENV: &str = "DAP_TEST_SKIP_LOG";

/// Reports that `test` (or a part of it) cannot run on this machine, for `reason`: on
/// stderr and, when [`SKIP_LOG_ENV`] is set, as one line `SKIP <test>: <reason>` appended to
/// that file. The caller then returns: the test harness still counts it as passed, which
/// is why the skip has to be recorded somewhere the harness does not swallow.
///
/// Panics when the log is set but cannot be written: a skip that nobody sees is what this
/// exists to prevent.
pub fn skip(test: &str, reason: &str) {
    let log = std::env::var_os(SKIP_LOG_ENV);
    if let Err(e) = skip_to(log.as_deref().map(Path::new), test, reason) {
        panic!("{test}: cannot append the skip to ${SKIP_LOG_ENV} ({}): {e}", log.unwrap_or_default().to_string_lossy());
    }
}

/// [`skip`] with the log given.
pub fn skip_to(log: Option<&Path>, test: &str, reason: &str) -> std::io::Result<()> {
    // One line per skip, newlines in the reason flattened so the count stays a line count.
    let line = format!("SKIP {test}: {}\n", reason.replace('\n', " "));
    eprint!("{line}");
    match log {
        // Append mode and a single write_all of the whole line: lines of tests running in
        // parallel (threads, and the separate test binaries) do not interleave.
        Some(path) => std::fs::OpenOptions::new().create(true).append(true).open(path)?.write_all(line.as_bytes()),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skips_append_one_line_each() {
        let path = std::env::temp_dir().join(format!("dap-skip-log-{}.txt", std::process::id()));
        let _ = std::fs::remove_file(&path);
        skip_to(Some(&path), "a", "no AVX-512").unwrap();
        skip_to(Some(&path), "b", "two\nlines").unwrap();
        skip_to(None, "c", "not logged").unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, "SKIP a: no AVX-512\nSKIP b: two lines\n");
        let _ = std::fs::remove_file(&path);
        assert!(skip_to(Some(Path::new("/nonexistent-dir/x/log")), "d", "r").is_err());
    }
}
