//! Errors of the numeric core. Ops never panic on input-dependent shapes: a model built
//! from a user's weights file or fed a user's stream must fail with a message, not abort.
//!
//! The bottom of the crate (docs/ARCHITECTURE.md, "Rust layers"): it uses no other module.
//! The weights file's errors ([`WeightError`], [`WeightProblem`]) live here, beside the
//! [`Error`] that wraps them; `weights` (which raises them) re-exports them.

use std::fmt;
use std::path::PathBuf;

/// An error from a tensor op or a model module.
#[derive(Debug)]
pub enum Error {
    /// Shapes that do not fit the op, e.g. a conv input with the wrong channel count.
    Shape { op: &'static str, msg: String },
    /// A bad argument that is not a shape (stride 0, heads not dividing the width, ...).
    Invalid { op: &'static str, msg: String },
    /// A weights file problem surfaced while building a module.
    Weights(WeightError),
    /// A model config (models/*.json, or the JSON in a weights file's metadata) that is
    /// missing a key or has an invalid value; the message names the key.
    Config(String),
}

impl Error {
    pub(crate) fn shape(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Shape { op, msg: msg.into() }
    }
    pub(crate) fn invalid(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Invalid { op, msg: msg.into() }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape { op, msg } => write!(f, "{op}: shape error: {msg}"),
            Error::Invalid { op, msg } => write!(f, "{op}: invalid argument: {msg}"),
            Error::Weights(e) => write!(f, "{e}"),
            Error::Config(msg) => write!(f, "invalid model config: {msg}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Weights(e) => Some(e),
            _ => None,
        }
    }
}

impl From<WeightError> for Error {
    fn from(e: WeightError) -> Self {
        Error::Weights(e)
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// One thing wrong with one named tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WeightProblem {
    /// The model needs `name` but the file lacks it.
    Missing { name: String, expected: Vec<usize> },
    /// The file has `name` with another shape.
    WrongShape { name: String, expected: Vec<usize>, found: Vec<usize> },
    /// The file has `name` in another dtype (the runtime reads F32 weights only).
    WrongDtype { name: String, expected: String, found: String },
    /// The file has `name` but the model never used it (a config/weights mismatch).
    Unexpected { name: String, shape: Vec<usize> },
    /// `name` holds NaN, infinite or overflowing (|x| > [`MAX_WEIGHT_MAGNITUDE`]) values:
    /// `count` of them, the first at flat index `first`.
    BadValues { name: String, count: usize, first: usize, value: String },
    /// The config asks for `name` with `expected`, far more than the file holds (see
    /// [`crate::weights::PLACEHOLDER_BUDGET`]): the config does not fit the weights. Nothing that size is
    /// allocated, and the model is not built further.
    Oversized { name: String, expected: Vec<usize>, found: Option<Vec<usize>> },
}

/// Weights beyond this magnitude overflow f32 in the first products of the forward pass
/// (trained weights are many orders of magnitude smaller); they are rejected like NaN.
pub const MAX_WEIGHT_MAGNITUDE: f32 = 1e30;

impl WeightProblem {
    pub fn name(&self) -> &str {
        match self {
            WeightProblem::Missing { name, .. }
            | WeightProblem::WrongShape { name, .. }
            | WeightProblem::WrongDtype { name, .. }
            | WeightProblem::Unexpected { name, .. }
            | WeightProblem::BadValues { name, .. }
            | WeightProblem::Oversized { name, .. } => name,
        }
    }
}

impl fmt::Display for WeightProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WeightProblem::Missing { name, expected } => write!(f, "missing: {name} (expected shape {expected:?})"),
            WeightProblem::WrongShape { name, expected, found } => {
                write!(f, "wrong shape: {name} is {found:?}, expected {expected:?}")
            }
            WeightProblem::WrongDtype { name, expected, found } => {
                write!(f, "wrong dtype: {name} is {found}, expected {expected}")
            }
            WeightProblem::Unexpected { name, shape } => {
                write!(f, "unexpected (not used by the model): {name} {shape:?}")
            }
            WeightProblem::BadValues { name, count, first, value } => write!(
                f,
                "bad values: {name} has {count} NaN, infinite or |x| > {MAX_WEIGHT_MAGNITUDE:e} values (first at index \
                 {first}: {value})"
            ),
            WeightProblem::Oversized { name, expected, found } => {
                let found = match found {
                    Some(s) => format!("the file's is {s:?}"),
                    None => "the file lacks it".to_string(),
                };
                write!(
                    f,
                    "config does not fit the weights: {name} would be {expected:?} ({found}), more than this runtime \
                     stands in for; the model was not built further"
                )
            }
        }
    }
}

/// Why a weights file could not be opened or did not fit the model.
#[derive(Debug)]
pub enum WeightError {
    /// The file could not be opened or mapped (not found, permissions, ...).
    Io { path: PathBuf, source: std::io::Error },
    /// Shorter than the 8-byte header length.
    Truncated { path: PathBuf, len: u64 },
    /// The declared header length runs past the end of the file (or exceeds safetensors' limit).
    HeaderLength { path: PathBuf, header_len: u64, file_len: u64 },
    /// The header is not valid UTF-8 JSON of the safetensors schema.
    InvalidHeader { path: PathBuf, msg: String },
    /// Tensor offsets/sizes disagree with the header or the file length (truncated data).
    InvalidData { path: PathBuf, msg: String },
    /// `__metadata__` missing, or `format`/`version`/`config` absent or wrong.
    Metadata { path: PathBuf, msg: String },
    /// Every per-tensor problem found while building a model, by name.
    Problems { path: PathBuf, problems: Vec<WeightProblem> },
}

impl fmt::Display for WeightError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WeightError::Io { path, source } => write!(f, "cannot read weights file {}: {source}", path.display()),
            WeightError::Truncated { path, len } => write!(
                f,
                "weights file {} is truncated: {len} bytes, shorter than the 8-byte safetensors header length",
                path.display()
            ),
            WeightError::HeaderLength { path, header_len, file_len } => write!(
                f,
                "weights file {}: header length {header_len} runs past the end of the file ({file_len} bytes); \
                 truncated or not a safetensors file",
                path.display()
            ),
            WeightError::InvalidHeader { path, msg } => {
                write!(f, "weights file {}: invalid safetensors JSON header: {msg}", path.display())
            }
            WeightError::InvalidData { path, msg } => {
                write!(f, "weights file {}: tensor data does not match the header: {msg}", path.display())
            }
            WeightError::Metadata { path, msg } => write!(f, "weights file {}: {msg}", path.display()),
            WeightError::Problems { path, problems } => {
                write!(f, "weights file {} does not fit the model ({} problems):", path.display(), problems.len())?;
                for p in problems {
                    write!(f, "\n  {p}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for WeightError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            WeightError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
