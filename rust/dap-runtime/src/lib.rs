//! DAP-Pose inference runtime (see docs/DESIGN.md, kept in sync with `python/dap`).
//!
//! Numeric core: [`tensor::Tensor`], the ops in [`ops`], weight loading in [`weights`];
//! docs/RUNTIME.md describes them. The model ([`model::DapPose`], one module per
//! python/dap/model file) is assembled from them.
//!
//! The modules use each other one way, in the layer order of docs/ARCHITECTURE.md ("Rust
//! layers"; tests/test_rust_layers.py checks it). This file only declares and re-exports.

pub mod error;
pub mod file;
#[doc(hidden)]
pub mod fuzz_entry;
pub mod input;
pub mod model;
pub mod ops;
pub mod pose;
pub mod stream;
pub mod tensor;
#[doc(hidden)]
pub mod test_support;
pub mod weights;

pub use error::{Error, Result, WeightError, WeightProblem};
pub use model::{DapPose, ModelConfig};
pub use tensor::Tensor;
pub use weights::{Scope, Weights, WeightsReport};
