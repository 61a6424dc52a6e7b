//! Errors of the numeric core. Ops never panic on input-dependent shapes: a model built
//! from a user's weights file or fed a user's stream must fail with a message, not abort.

use std::fmt;

use crate::weights::WeightError;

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
