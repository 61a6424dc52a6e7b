//! Python bindings of the DAP-Pose Rust runtime: the `dap_runtime` module.
//!
//! ```python
//! import dap_runtime
//! model = dap_runtime.Model("exported/model.safetensors")   # precision="bf16": bf16 kernels
//! model.config                      # the config JSON from the weights' metadata
//! out = model.forward(images, imu, gnss, imu_valid)
//! out["decoder.pose"]               # (B, N, 6); every golden name of docs/EXPORT.md
//! ```
//!
//! `forward` takes numpy arrays (or anything `numpy.asarray` accepts): images
//! (B, S, 3, H, W) float32 in [0, 1], imu (B, N, J, L, 6), gnss (B, N, 4) (VIG; None in
//! VI), imu_valid (B, N, J) bool (None = all valid). It returns a dict of numpy arrays
//! under the golden names (visual, inertial, gnss, dta_v.sim, dta_v.argmax, dta_g.*,
//! align_v, align_g, bcf.fused, decoder.pose, poses, step.*) plus the names python's
//! `DAPPose.forward` uses (pose, sim_v, shift_v, sim_g, shift_g, fused). The GIL is released
//! while the model runs. Every error (file, weights, config, input shape) is a ValueError
//! carrying the runtime's message. `dap_runtime.set_num_threads(n)` (before the first
//! forward) sizes the thread pool; default RAYON_NUM_THREADS, else one thread per CPU.
//! `dap_runtime.eskf_frame_steps(...)` runs the stream's GNSS/INS camera steps
//! (`model::ins::EskfFrame`, python `dap.ins.EskfFrame`) over given pairs, for the parity
//! test (tests/test_ins.py).

use std::path::PathBuf;

use dap_runtime::model::ins::EskfFrame;
use dap_runtime::model::{DapPose, NamedTensor};
use dap_runtime::Tensor;
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// `numpy.ascontiguousarray(obj, dtype)` as an owned (data, shape).
fn contiguous<'py>(obj: &Bound<'py, PyAny>, dtype: &str) -> PyResult<Bound<'py, PyAny>> {
    let np = obj.py().import("numpy")?;
    np.call_method1("ascontiguousarray", (obj, dtype))
}

fn to_tensor(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Tensor> {
    let arr = contiguous(obj, "float32").map_err(|e| value_error(format!("{what}: not convertible to a float32 array: {e}")))?;
    let arr = arr.cast::<PyArrayDyn<f32>>().map_err(|e| value_error(format!("{what}: {e}")))?;
    let ro = arr.readonly();
    let data = ro.as_slice().map_err(|e| value_error(format!("{what}: {e}")))?.to_vec();
    Tensor::new(data, ro.shape()).map_err(value_error)
}

fn to_flags(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<bool>, Vec<usize>)> {
    let arr = contiguous(obj, "bool").map_err(|e| value_error(format!("{what}: not convertible to a bool array: {e}")))?;
    let arr = arr.cast::<PyArrayDyn<bool>>().map_err(|e| value_error(format!("{what}: {e}")))?;
    let ro = arr.readonly();
    let data = ro.as_slice().map_err(|e| value_error(format!("{what}: {e}")))?.to_vec();
    Ok((data, ro.shape().to_vec()))
}

fn to_f64(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let arr = contiguous(obj, "float64").map_err(|e| value_error(format!("{what}: not convertible to a float64 array: {e}")))?;
    let arr = arr.cast::<PyArrayDyn<f64>>().map_err(|e| value_error(format!("{what}: {e}")))?;
    let ro = arr.readonly();
    let data = ro.as_slice().map_err(|e| value_error(format!("{what}: {e}")))?.to_vec();
    Ok((data, ro.shape().to_vec()))
}

fn to_numpy<'py, T: numpy::Element>(py: Python<'py>, data: Vec<T>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    let arr = ArrayD::from_shape_vec(IxDyn(shape), data).map_err(value_error)?;
    Ok(arr.into_pyarray(py).into_any())
}

/// A DAP-Pose model loaded from a safetensors export (config from its metadata).
#[pyclass(module = "dap_runtime", name = "Model", frozen)]
struct Model {
    model: DapPose,
    path: PathBuf,
}

#[pymethods]
impl Model {
    /// Model(path, precision="fp32"): load and check a DAP-Pose weights file. precision
    /// "bf16" packs the convolutions and large Linear layers for the bf16 kernels (needs
    /// AVX512-BF16; ValueError on other CPUs).
    #[new]
    #[pyo3(signature = (path, precision = "fp32"))]
    fn new(py: Python<'_>, path: PathBuf, precision: &str) -> PyResult<Self> {
        let prec = dap_runtime::ops::gemm::Precision::parse(precision).map_err(value_error)?;
        let p = path.clone();
        let model = py.detach(move || dap_runtime::ops::gemm::with_precision(prec, || DapPose::load(&p))).map_err(value_error)?;
        Ok(Self { model, path })
    }

    /// The model config as JSON text (as stored in the weights' metadata).
    #[getter]
    fn config(&self) -> &str {
        self.model.config.json()
    }

    #[getter]
    fn name(&self) -> &str {
        &self.model.config.name
    }

    /// "VIG" or "VI".
    #[getter]
    fn modalities(&self) -> &str {
        self.model.config.modalities.as_str()
    }

    #[getter]
    fn use_dta(&self) -> bool {
        self.model.use_dta()
    }

    /// J, the number of candidate shifts (index i = shift offset_min + i).
    #[getter]
    fn num_candidates(&self) -> usize {
        self.model.num_candidates()
    }

    #[getter]
    fn offset_min(&self) -> i64 {
        self.model.config.offset_min
    }

    #[getter]
    fn offset_max(&self) -> i64 {
        self.model.config.offset_max
    }

    /// forward(images, imu, gnss=None, imu_valid=None, pair_dt=None, gnss_cam=None, gnss_cam_log_var=None)
    /// -> dict[str, numpy.ndarray] (pair_dt: (B, N) frame intervals in seconds for the motion
    /// prior; None = nominal; gnss_cam: (B, N, 3) GNSS steps in the pairs' camera frames, prior
    /// translation "gnss_step"; gnss_cam_log_var: (B, N) their stated log-variances,
    /// decoder.covariance_input "features+step_log_var")
    #[pyo3(signature = (images, imu, gnss=None, imu_valid=None, pair_dt=None, gnss_cam=None, gnss_cam_log_var=None))]
    #[allow(clippy::too_many_arguments)]
    fn forward<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        imu: &Bound<'py, PyAny>,
        gnss: Option<&Bound<'py, PyAny>>,
        imu_valid: Option<&Bound<'py, PyAny>>,
        pair_dt: Option<&Bound<'py, PyAny>>,
        gnss_cam: Option<&Bound<'py, PyAny>>,
        gnss_cam_log_var: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let gnss_cam_log_var =
            gnss_cam_log_var.filter(|d| !d.is_none()).map(|d| to_tensor(d, "gnss_cam_log_var")).transpose()?;
        let pair_dt = pair_dt.filter(|d| !d.is_none()).map(|d| to_tensor(d, "pair_dt")).transpose()?;
        let gnss_cam = gnss_cam.filter(|d| !d.is_none()).map(|d| to_tensor(d, "gnss_cam")).transpose()?;
        let images = to_tensor(images, "images")?;
        let imu = to_tensor(imu, "imu")?;
        let gnss = gnss.filter(|g| !g.is_none()).map(|g| to_tensor(g, "gnss")).transpose()?;
        let valid = match imu_valid.filter(|v| !v.is_none()) {
            Some(v) => {
                let (flags, shape) = to_flags(v, "imu_valid")?;
                if self.model.use_dta() && imu.rank() >= 2 {
                    let want = [imu.shape()[0], imu.shape()[1], self.model.num_candidates()];
                    if shape != want {
                        return Err(value_error(format!("imu_valid {shape:?}, expected (B, N, J) = {want:?}")));
                    }
                }
                Some(flags)
            }
            None => None,
        };
        let model = &self.model;
        let out = py
            .detach(|| {
                model.forward_full(
                    &images,
                    &imu,
                    gnss.as_ref(),
                    valid.as_deref(),
                    pair_dt.as_ref().map(|t| t.data()),
                    gnss_cam.as_ref().map(|t| t.data()),
                    gnss_cam_log_var.as_ref().map(|t| t.data()),
                )
            })
            .map_err(value_error)?;
        let dict = PyDict::new(py);
        for (name, t) in out.named() {
            let arr = match t {
                NamedTensor::F32(t) => {
                    let shape = t.shape().to_vec();
                    to_numpy(py, t.into_data(), &shape)?
                }
                NamedTensor::I64(v, s) => to_numpy(py, v, &s)?,
                NamedTensor::F64(v, s) => to_numpy(py, v, &s)?,
            };
            dict.set_item(name, arr)?;
        }
        // python DAPPose.forward's names for the same arrays
        for (alias, golden) in [
            ("pose", "decoder.pose"),
            ("log_var", "decoder.log_var"),
            ("fused", "bcf.fused"),
            ("sim_v", "dta_v.sim"),
            ("shift_v", "dta_v.argmax"),
            ("sim_g", "dta_g.sim"),
            ("shift_g", "dta_g.argmax"),
        ] {
            if let Some(v) = dict.get_item(golden)? {
                dict.set_item(alias, v)?;
            }
        }
        Ok(dict)
    }

    fn __repr__(&self) -> String {
        let c = &self.model.config;
        format!(
            "dap_runtime.Model({:?}, config={:?}, modalities={}, use_dta={}, {}x{}, S={}, J={})",
            self.path.display().to_string(),
            c.name,
            c.modalities.as_str(),
            c.use_dta,
            c.image_height,
            c.image_width,
            c.seq_len,
            c.n_candidates()
        )
    }
}

/// set_num_threads(n): size the runtime's thread pool (rayon's global pool). Call it before
/// the first forward; afterwards the pool exists and this raises ValueError. Without it
/// the pool has RAYON_NUM_THREADS threads, or one per CPU.
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<()> {
    if n == 0 {
        return Err(value_error("set_num_threads: n must be >= 1"));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| value_error(format!("set_num_threads: the thread pool already exists ({e}); call it before the first forward")))
}

/// num_threads(): threads of the runtime's pool (creates it with the default size if needed).
#[pyfunction]
fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// eskf_frame_steps(rotations, enu_steps, valid, imu, pair_dt, fixes, stated, start_rotation=None)
/// -> (steps (P, 3) float64, restarts, step_log_var (P,) float64): the camera-frame steps of
/// a stream of P pairs and the log-variance stated for each (`EskfFrame::step_log_var`) from
/// an EskfFrame started at `start_rotation` (3, 3) (None = identity), as python's
/// `EskfFrame(start_rotation).step(...)` pair by pair. rotations (P, 3, 3) the pairs' prior
/// rotations, enu_steps (P, 3), valid (P,) bool, imu (P, L, 6) each pair's IMU window
/// (L >= 2), pair_dt (P,) seconds, fixes (P, 3) frame k+1's ENU fix (a row with a NaN: no
/// fix), stated (P, 2) its stated horizontal / vertical variances (NaN: not stated).
#[pyfunction]
#[pyo3(signature = (rotations, enu_steps, valid, imu, pair_dt, fixes, stated, start_rotation=None))]
#[allow(clippy::too_many_arguments)]
fn eskf_frame_steps<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    enu_steps: &Bound<'py, PyAny>,
    valid: &Bound<'py, PyAny>,
    imu: &Bound<'py, PyAny>,
    pair_dt: &Bound<'py, PyAny>,
    fixes: &Bound<'py, PyAny>,
    stated: &Bound<'py, PyAny>,
    start_rotation: Option<&Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyAny>, u64, Bound<'py, PyAny>)> {
    let (rot, rot_shape) = to_f64(rotations, "rotations")?;
    let p = match rot_shape[..] {
        [p, 3, 3] => p,
        _ => return Err(value_error(format!("rotations {rot_shape:?}, expected (P, 3, 3)"))),
    };
    let (steps, shape) = to_f64(enu_steps, "enu_steps")?;
    if shape != [p, 3] {
        return Err(value_error(format!("enu_steps {shape:?}, expected (P, 3) = [{p}, 3]")));
    }
    let (flags, shape) = to_flags(valid, "valid")?;
    if shape != [p] {
        return Err(value_error(format!("valid {shape:?}, expected (P,) = [{p}]")));
    }
    let (windows, shape) = to_f64(imu, "imu")?;
    let l = match shape[..] {
        [q, l, 6] if q == p && l >= 2 => l,
        _ => return Err(value_error(format!("imu {shape:?}, expected (P, L, 6) with P = {p}, L >= 2"))),
    };
    let (dts, shape) = to_f64(pair_dt, "pair_dt")?;
    if shape != [p] {
        return Err(value_error(format!("pair_dt {shape:?}, expected (P,) = [{p}]")));
    }
    let (fix, shape) = to_f64(fixes, "fixes")?;
    if shape != [p, 3] {
        return Err(value_error(format!("fixes {shape:?}, expected (P, 3) = [{p}, 3]")));
    }
    let (var, shape) = to_f64(stated, "stated")?;
    if shape != [p, 2] {
        return Err(value_error(format!("stated {shape:?}, expected (P, 2) = [{p}, 2]")));
    }
    let start = match start_rotation.filter(|r| !r.is_none()) {
        Some(r) => {
            let (m, shape) = to_f64(r, "start_rotation")?;
            if shape != [3, 3] {
                return Err(value_error(format!("start_rotation {shape:?}, expected (3, 3)")));
            }
            nalgebra::Matrix3::from_row_slice(&m)
        }
        None => nalgebra::Matrix3::identity(),
    };
    let (out, restarts, log_var) = py
        .detach(|| {
            let mut frame = EskfFrame::new(start);
            let mut out = Vec::with_capacity(p * 3);
            let mut log_var = Vec::with_capacity(p);
            for k in 0..p {
                let rel = nalgebra::Matrix3::from_row_slice(&rot[k * 9..k * 9 + 9]);
                let row = |v: &[f64], w: usize| v[k * w..k * w + w].to_vec();
                let (d, f, s) = (row(&steps, 3), row(&fix, 3), row(&var, 2));
                let step = frame.step(
                    &rel,
                    [d[0], d[1], d[2]],
                    flags[k],
                    &windows[k * l * 6..(k + 1) * l * 6],
                    dts[k],
                    Some([f[0], f[1], f[2]]),
                    Some([s[0], s[1]]),
                )?;
                out.extend_from_slice(&step);
                log_var.push(frame.step_log_var());
            }
            Ok::<_, dap_runtime::Error>((out, frame.restarts(), log_var))
        })
        .map_err(value_error)?;
    Ok((to_numpy(py, out, &[p, 3])?, restarts, to_numpy(py, log_var, &[p])?))
}

/// DAP-Pose Rust runtime (eval-mode forward pass of a dap.export model).
#[pymodule(name = "dap_runtime")]
fn dap_runtime_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(eskf_frame_steps, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
