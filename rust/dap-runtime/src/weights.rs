//! Loading safetensors weights (docs/DESIGN.md section 6) with precise, collected errors.
//!
//! A model is built from many hundred named tensors. Failing at the first bad name would
//! make a user fix them one rebuild at a time, so module constructors draw tensors from a
//! [`WeightsReport`], which records every missing, mis-shaped, mis-typed and (at
//! [`WeightsReport::finish`]) unused tensor and reports them all together by name.
//! The error types ([`WeightError`], [`WeightProblem`]) are defined in `error` (the bottom
//! of the crate, so that `Error` can wrap them) and re-exported here.

use std::cell::RefCell;
use std::collections::{BTreeSet, HashMap, HashSet};
use std::fmt;
use std::fs::File;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use safetensors::tensor::{Dtype, Metadata, SafeTensorError, SafeTensors, TensorInfo};

pub use crate::error::{WeightError, WeightProblem, MAX_WEIGHT_MAGNITUDE};
use crate::file::require_regular_file;
use crate::tensor::Tensor;

/// Value of `__metadata__["format"]` in a DAP-Pose weights file.
pub const FORMAT: &str = "dap-pose";
/// Major format version this runtime reads (`__metadata__["version"]`, "1" or "1.x").
pub const FORMAT_VERSION_MAJOR: u64 = 1;

/// The most values (f32) a [`WeightsReport`] allocates as zero stand-ins for tensors that
/// are missing or mis-shaped (so construction goes on and finds every problem): a config
/// that disagrees with the file by more than this stops the build instead of allocating
/// what it asks for (e.g. channel counts in the millions).
pub const PLACEHOLDER_BUDGET: usize = 32 << 20;

enum Storage {
    Mapped(Mmap),
    Owned(Vec<u8>),
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Mapped(m) => m,
            Storage::Owned(v) => v,
        }
    }
}

/// A parsed safetensors file: the mapped bytes plus its header.
pub struct Weights {
    path: PathBuf,
    storage: Storage,
    data_start: usize,
    header: Metadata,
    config: Option<serde_json::Value>,
}

impl fmt::Debug for Weights {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Weights({}, {} tensors)", self.path.display(), self.header.tensors().len())
    }
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

impl Weights {
    /// Opens a DAP-Pose weights file: safetensors with `__metadata__` holding
    /// `format = "dap-pose"`, a supported `version` and the model `config` as JSON.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, WeightError> {
        let w = Self::open_any(path)?;
        w.check_dap_metadata()
    }

    /// Opens any safetensors file without metadata checks (golden fixtures, tools).
    pub fn open_any(path: impl AsRef<Path>) -> Result<Self, WeightError> {
        let path = path.as_ref().to_path_buf();
        require_regular_file(&path).map_err(|source| WeightError::Io { path: path.clone(), source })?;
        let file = File::open(&path).map_err(|source| WeightError::Io { path: path.clone(), source })?;
        // SAFETY: the map is read-only; as with every mmap-based loader, a file truncated
        // or rewritten by another process while mapped is outside what we can guard against.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|source| WeightError::Io { path: path.clone(), source })?;
        Self::parse(path, Storage::Mapped(mmap))
    }

    /// A DAP-Pose weights file held in memory (e.g. embedded or received over the wire).
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, WeightError> {
        Self::parse(PathBuf::from("<memory>"), Storage::Owned(bytes))?.check_dap_metadata()
    }

    /// Any safetensors buffer held in memory, without metadata checks.
    pub fn from_bytes_any(bytes: Vec<u8>) -> Result<Self, WeightError> {
        Self::parse(PathBuf::from("<memory>"), Storage::Owned(bytes))
    }

    fn parse(path: PathBuf, storage: Storage) -> Result<Self, WeightError> {
        let bytes = storage.bytes();
        let file_len = bytes.len() as u64;
        // Check the framing ourselves first: safetensors' own errors do not say which bound failed.
        if bytes.len() < 8 {
            return Err(WeightError::Truncated { path, len: file_len });
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&bytes[..8]);
        let header_len = u64::from_le_bytes(len8);
        if header_len > file_len - 8 {
            return Err(WeightError::HeaderLength { path, header_len, file_len });
        }
        let (n, header) = match SafeTensors::read_metadata(bytes) {
            Ok(v) => v,
            Err(e) => return Err(Self::map_parse_error(path, bytes, header_len as usize, e)),
        };
        let mut w = Weights { path, storage, data_start: 8 + n, header, config: None };
        if let Some(cfg) = w.metadata().and_then(|m| m.get("config")).cloned() {
            // Parsed here so every consumer sees the same JSON; a bad config is only an
            // error for `open` (checked there), tools reading raw files may not care.
            w.config = serde_json::from_str(&cfg).ok();
        }
        Ok(w)
    }

    fn map_parse_error(path: PathBuf, bytes: &[u8], header_len: usize, e: SafeTensorError) -> WeightError {
        let file_len = bytes.len() as u64;
        match e {
            SafeTensorError::HeaderTooSmall => WeightError::Truncated { path, len: file_len },
            SafeTensorError::HeaderTooLarge | SafeTensorError::InvalidHeaderLength => {
                WeightError::HeaderLength { path, header_len: header_len as u64, file_len }
            }
            SafeTensorError::InvalidHeader => WeightError::InvalidHeader { path, msg: "header is not UTF-8".into() },
            SafeTensorError::InvalidHeaderStart
            | SafeTensorError::InvalidHeaderDeserialization
            | SafeTensorError::JsonError(_) => {
                // Re-parse to recover serde's line/column message, which safetensors drops.
                let raw = &bytes[8..8 + header_len];
                let msg = match serde_json::from_slice::<serde_json::Value>(raw) {
                    Err(je) => je.to_string(),
                    Ok(_) => "valid JSON but not a safetensors header (tensor entries need dtype, shape, data_offsets)"
                        .to_string(),
                };
                WeightError::InvalidHeader { path, msg }
            }
            SafeTensorError::MetadataIncompleteBuffer => WeightError::InvalidData {
                path,
                msg: "the tensor data ends elsewhere than the file does (truncated or padded file)".into(),
            },
            SafeTensorError::InvalidOffset(name) => {
                WeightError::InvalidData { path, msg: format!("tensor {name} has invalid data offsets") }
            }
            SafeTensorError::TensorInvalidInfo | SafeTensorError::ValidationOverflow => WeightError::InvalidData {
                path,
                msg: "a tensor's byte size disagrees with its dtype and shape".into(),
            },
            other => WeightError::InvalidData { path, msg: other.to_string() },
        }
    }

    fn check_dap_metadata(self) -> Result<Self, WeightError> {
        let err = |msg: String| WeightError::Metadata { path: self.path.clone(), msg };
        let meta = self.metadata().ok_or_else(|| {
            err(format!("no __metadata__ in the header: not a {FORMAT} export (format, version and config are required)"))
        })?;
        match meta.get("format") {
            None => return Err(err(format!("__metadata__ lacks \"format\" (expected \"{FORMAT}\")"))),
            Some(f) if f != FORMAT => {
                return Err(err(format!("__metadata__ format is \"{f}\", expected \"{FORMAT}\"")))
            }
            Some(_) => {}
        }
        let version = meta.get("version").ok_or_else(|| err("__metadata__ lacks \"version\"".into()))?;
        let major = version.split('.').next().and_then(|s| s.trim().parse::<u64>().ok());
        if major != Some(FORMAT_VERSION_MAJOR) {
            return Err(err(format!(
                "unsupported format version \"{version}\" (this runtime reads {FORMAT_VERSION_MAJOR}.x)"
            )));
        }
        let cfg = meta.get("config").ok_or_else(|| err("__metadata__ lacks \"config\" (the model config JSON)".into()))?;
        if let Err(e) = serde_json::from_str::<serde_json::Value>(cfg) {
            return Err(err(format!("__metadata__ config is not valid JSON: {e}")));
        }
        Ok(self)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `__metadata__` string map, if the file has one.
    pub fn metadata(&self) -> Option<&HashMap<String, String>> {
        self.header.metadata().as_ref()
    }

    /// `__metadata__["version"]`.
    pub fn version(&self) -> Option<&str> {
        self.metadata().and_then(|m| m.get("version")).map(String::as_str)
    }

    /// The parsed model config (`__metadata__["config"]`); always present after [`Weights::open`].
    pub fn config(&self) -> Option<&serde_json::Value> {
        self.config.as_ref()
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.header.tensors().into_keys().collect();
        v.sort();
        v
    }

    pub fn contains(&self, name: &str) -> bool {
        self.header.info(name).is_some()
    }

    /// Shape of `name` as stored.
    pub fn shape_of(&self, name: &str) -> Option<&[usize]> {
        self.header.info(name).map(|i| i.shape.as_slice())
    }

    /// Dtype of `name` as stored ("F32", "I64", ...).
    pub fn dtype_of(&self, name: &str) -> Option<String> {
        self.header.info(name).map(|i| dtype_name(i.dtype))
    }

    fn raw(&self, info: &TensorInfo) -> &[u8] {
        let (s, e) = info.data_offsets;
        &self.storage.bytes()[self.data_start + s..self.data_start + e]
    }

    fn problem(&self, p: WeightProblem) -> WeightError {
        WeightError::Problems { path: self.path.clone(), problems: vec![p] }
    }

    /// Checks `name` against `shape` and dtype F32 without reading it.
    fn check(&self, name: &str, shape: &[usize]) -> Result<&TensorInfo, WeightProblem> {
        let info = self
            .header
            .info(name)
            .ok_or_else(|| WeightProblem::Missing { name: name.into(), expected: shape.to_vec() })?;
        if info.dtype != Dtype::F32 {
            return Err(WeightProblem::WrongDtype {
                name: name.into(),
                expected: "F32".into(),
                found: dtype_name(info.dtype),
            });
        }
        if info.shape != shape {
            return Err(WeightProblem::WrongShape {
                name: name.into(),
                expected: shape.to_vec(),
                found: info.shape.clone(),
            });
        }
        Ok(info)
    }

    fn decode_f32(&self, info: &TensorInfo) -> Tensor {
        let data: Vec<f32> = self
            .raw(info)
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        self.release_pages(info);
        // The header validation guarantees bytes == 4 * prod(shape) for F32.
        Tensor::new(data, &info.shape).unwrap_or_else(|_| Tensor::zeros(&info.shape))
    }

    /// Drops the mapped pages of a tensor once it is decoded: the model keeps the decoded
    /// (and packed) copy, so the file's pages would otherwise stay resident next to it and
    /// double the load's peak RSS. Only pages inside the tensor's bytes (a neighbour's
    /// partial page stays mapped); a later read of the range faults the pages in again
    /// from the file, so this changes memory use only, never the bytes read.
    fn release_pages(&self, info: &TensorInfo) {
        #[cfg(unix)]
        if let Storage::Mapped(m) = &self.storage {
            const PAGE: usize = 4096;
            let (s, e) = info.data_offsets;
            let (s, e) = ((self.data_start + s).next_multiple_of(PAGE), (self.data_start + e) / PAGE * PAGE);
            if e > s {
                // SAFETY: the map is shared, read-only and file-backed (`Mmap::map`):
                // MADV_DONTNEED drops the resident pages and the next access re-reads the
                // same bytes from the file; no borrow of the range is live here. An error
                // (unsupported advice) only means the pages stay resident.
                let _ = unsafe { m.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, s, e - s) };
            }
        }
    }

    /// The F32 tensor `name`, which must have exactly `shape`. Values are not checked here
    /// (golden fixtures hold -inf masks); a model's weights are, by [`WeightsReport::get`].
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, WeightError> {
        let info = self.check(name, shape).map_err(|p| self.problem(p))?;
        Ok(self.decode_f32(info))
    }

    /// The F32 tensor `name` with whatever shape it has (fixtures, inspection).
    pub fn get_any(&self, name: &str) -> Result<Tensor, WeightError> {
        let info = self
            .header
            .info(name)
            .ok_or_else(|| self.problem(WeightProblem::Missing { name: name.into(), expected: vec![] }))?;
        let shape = info.shape.clone();
        self.get(name, &shape)
    }

    fn info_of_dtype(&self, name: &str, dtype: Dtype) -> Result<&TensorInfo, WeightError> {
        let info = self
            .header
            .info(name)
            .ok_or_else(|| self.problem(WeightProblem::Missing { name: name.into(), expected: vec![] }))?;
        if info.dtype != dtype {
            return Err(self.problem(WeightProblem::WrongDtype {
                name: name.into(),
                expected: dtype_name(dtype),
                found: dtype_name(info.dtype),
            }));
        }
        Ok(info)
    }

    /// An I64 tensor (e.g. golden argmax indices) as (values, shape).
    pub fn get_i64(&self, name: &str) -> Result<(Vec<i64>, Vec<usize>), WeightError> {
        let info = self.info_of_dtype(name, Dtype::I64)?;
        let v = self
            .raw(info)
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        Ok((v, info.shape.clone()))
    }

    /// A BOOL or U8 tensor (validity masks; numpy-side exporters often write bools as
    /// U8) as (values != 0, shape).
    pub fn get_bool(&self, name: &str) -> Result<(Vec<bool>, Vec<usize>), WeightError> {
        let info = match self.info_of_dtype(name, Dtype::BOOL) {
            Ok(i) => i,
            Err(_) if self.header.info(name).is_some_and(|i| i.dtype == Dtype::U8) => self.info_of_dtype(name, Dtype::U8)?,
            Err(e) => return Err(e),
        };
        Ok((self.raw(info).iter().map(|&b| b != 0).collect(), info.shape.clone()))
    }

    /// An F64 tensor (e.g. golden composed poses) as (values, shape).
    pub fn get_f64(&self, name: &str) -> Result<(Vec<f64>, Vec<usize>), WeightError> {
        let info = self.info_of_dtype(name, Dtype::F64)?;
        let v = self
            .raw(info)
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        Ok((v, info.shape.clone()))
    }

    /// A report that checks every tensor of the file for use at [`WeightsReport::finish`].
    pub fn report(&self) -> WeightsReport<'_> {
        WeightsReport::new(self)
    }
}

/// The [`WeightProblem::BadValues`] of `data`, if any value is not finite or too large.
fn bad_values(name: &str, data: &[f32]) -> Option<WeightProblem> {
    let bad = |v: &f32| !(v.abs() <= MAX_WEIGHT_MAGNITUDE); // NaN compares false
    let first = data.iter().position(bad)?;
    let count = data[first..].iter().filter(|v| bad(v)).count();
    Some(WeightProblem::BadValues { name: name.to_string(), count, first, value: data[first].to_string() })
}

#[derive(Default)]
struct ReportState {
    used: HashSet<String>,
    problems: Vec<WeightProblem>,
    /// Values allocated so far as zero stand-ins (see [`PLACEHOLDER_BUDGET`]).
    placeholder_values: usize,
    /// A stand-in was refused: the build stops, so unused tensors are not listed.
    over_budget: bool,
}

/// Accumulates weight problems while a model is built; see the module docs.
///
/// Getters never fail: on a problem they record it and hand back zeros of the expected
/// shape so that construction goes on and finds the remaining problems too. Nothing built
/// from a report may be used before [`WeightsReport::finish`] returned `Ok`.
pub struct WeightsReport<'w> {
    weights: &'w Weights,
    /// Only names under this prefix count as unexpected when unused.
    unused_prefix: String,
    state: RefCell<ReportState>,
}

impl<'w> WeightsReport<'w> {
    pub fn new(weights: &'w Weights) -> Self {
        Self::under(weights, "")
    }

    /// Like [`WeightsReport::new`] but only tensors whose names start with `prefix` must
    /// be used (building one sub-module from a file that holds several).
    pub fn under(weights: &'w Weights, prefix: &str) -> Self {
        Self { weights, unused_prefix: prefix.to_string(), state: RefCell::new(ReportState::default()) }
    }

    pub fn weights(&self) -> &'w Weights {
        self.weights
    }

    /// The root scope (no prefix).
    pub fn root(&self) -> Scope<'_, 'w> {
        Scope { report: self, prefix: String::new() }
    }

    /// A scope whose names are `prefix.name`.
    pub fn pp(&self, prefix: &str) -> Scope<'_, 'w> {
        self.root().pp(prefix)
    }

    fn record(&self, p: WeightProblem) {
        self.state.borrow_mut().problems.push(p);
    }

    fn mark(&self, name: &str) {
        self.state.borrow_mut().used.insert(name.to_string());
    }

    /// The tensor `name` of exactly `shape`, or zeros of `shape` with the problem recorded.
    /// A stand-in that would take the report past [`PLACEHOLDER_BUDGET`] is not allocated:
    /// the problem is recorded as [`WeightProblem::Oversized`] and an empty tensor of the same
    /// rank comes back, on which the module constructors fail (see `DapPose::from_weights`).
    pub fn get(&self, name: &str, shape: &[usize]) -> Tensor {
        self.mark(name);
        match self.weights.check(name, shape) {
            Ok(info) => {
                let t = self.weights.decode_f32(info);
                if let Some(p) = bad_values(name, t.data()) {
                    self.record(p);
                }
                t
            }
            Err(p) => {
                let numel = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).unwrap_or(usize::MAX);
                let mut state = self.state.borrow_mut();
                if state.over_budget || numel > PLACEHOLDER_BUDGET - state.placeholder_values {
                    state.over_budget = true;
                    let found = self.weights.shape_of(name).map(<[usize]>::to_vec);
                    state.problems.push(WeightProblem::Oversized { name: name.into(), expected: shape.to_vec(), found });
                    return Tensor::zeros(&vec![0; shape.len()]);
                }
                state.placeholder_values += numel;
                state.problems.push(p);
                Tensor::zeros(shape)
            }
        }
    }

    /// An optional tensor (e.g. a bias a config may leave out): `None` if absent, else as
    /// [`WeightsReport::get`].
    pub fn get_opt(&self, name: &str, shape: &[usize]) -> Option<Tensor> {
        if self.weights.contains(name) {
            Some(self.get(name, shape))
        } else {
            None
        }
    }

    /// Marks `name` used without reading it (e.g. BatchNorm's `num_batches_tracked`).
    pub fn skip(&self, name: &str) {
        if self.weights.contains(name) {
            self.mark(name);
        }
    }

    /// Problems so far, not counting unused tensors.
    pub fn problems(&self) -> Vec<WeightProblem> {
        self.state.borrow().problems.clone()
    }

    /// Adds every unused tensor under the prefix as [`WeightProblem::Unexpected`] and
    /// errors listing all problems, or returns `Ok` if there are none.
    pub fn finish(self) -> Result<(), WeightError> {
        let state = self.state.into_inner();
        let mut problems = state.problems;
        // after an oversized stand-in the build stopped early: "unused" would mean "not reached"
        let unused: BTreeSet<String> = if state.over_budget {
            BTreeSet::new()
        } else {
            self.weights
                .names()
                .into_iter()
                .filter(|n| n.starts_with(&self.unused_prefix) && !state.used.contains(n))
                .collect()
        };
        for name in unused {
            let shape = self.weights.shape_of(&name).map(<[usize]>::to_vec).unwrap_or_default();
            problems.push(WeightProblem::Unexpected { name, shape });
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(WeightError::Problems { path: self.weights.path.clone(), problems })
        }
    }
}

/// A name prefix inside a [`WeightsReport`], as module paths nest in a torch `state_dict`.
#[derive(Clone)]
pub struct Scope<'r, 'w> {
    report: &'r WeightsReport<'w>,
    prefix: String,
}

impl<'r, 'w> Scope<'r, 'w> {
    /// Full name of `leaf` in this scope.
    pub fn name(&self, leaf: &str) -> String {
        if self.prefix.is_empty() {
            leaf.to_string()
        } else if leaf.is_empty() {
            self.prefix.clone()
        } else {
            format!("{}.{leaf}", self.prefix)
        }
    }

    /// A nested scope `self.prefix.sub`.
    pub fn pp(&self, sub: &str) -> Scope<'r, 'w> {
        Scope { report: self.report, prefix: self.name(sub) }
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    pub fn contains(&self, leaf: &str) -> bool {
        self.report.weights.contains(&self.name(leaf))
    }

    pub fn get(&self, leaf: &str, shape: &[usize]) -> Tensor {
        self.report.get(&self.name(leaf), shape)
    }

    pub fn get_opt(&self, leaf: &str, shape: &[usize]) -> Option<Tensor> {
        self.report.get_opt(&self.name(leaf), shape)
    }

    pub fn skip(&self, leaf: &str) {
        self.report.skip(&self.name(leaf))
    }

    /// Shape of `leaf` as stored, for modules whose sizes are read from the file.
    pub fn shape_of(&self, leaf: &str) -> Option<Vec<usize>> {
        self.report.weights.shape_of(&self.name(leaf)).map(<[usize]>::to_vec)
    }
}

#[cfg(test)]
#[path = "weights_tests.rs"]
mod tests;
