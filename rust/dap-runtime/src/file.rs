//! Opening files: the one check every reader runs on a path before it opens (or maps) it.
//! A leaf below `weights` and `input`, which both read user-given paths.

use std::path::Path;

/// Refuses a path that is not a regular file (a FIFO, socket or device) before it is
/// opened: opening a FIFO blocks until a writer appears, and a stream has no length to map.
/// Pipe a recording into a file first.
pub fn require_regular_file(path: &Path) -> std::io::Result<()> {
    let meta = std::fs::metadata(path)?;
    if meta.is_file() {
        return Ok(());
    }
    let kind = if meta.is_dir() { "a directory" } else { "not a regular file (a FIFO, socket or device)" };
    Err(std::io::Error::new(
        std::io::ErrorKind::InvalidInput,
        format!("{kind}; the runtime reads (memory-maps) regular files only: write the stream to a file first"),
    ))
}
