//! Model parity against PyTorch: the committed fixtures tests/fixtures/model_<name>.safetensors
//! (weights + config in the metadata) and golden_<name>.safetensors (inputs and every
//! module's output, written by `python -m dap.export --write-test-fixtures`; names in
//! docs/EXPORT.md). Every golden tensor is compared: F32/F64 with
//! |got - want| <= `TOL` * max(|want|, rms(want)) (relative, and relative to the tensor's
//! scale near zero: the poses have a median |want| of 5e-3), argmax indices exactly. `fixtures_match_pytorch`
//! runs every fp32 backend this CPU has (`gemm::with_backend`): the portable one always, the
//! AVX-512 kernels (and Winograd) where the CPU has AVX-512F, whatever `DAP_SGEMM` says.
//! `cargo test --release -p dap-runtime --test model_golden -- --nocapture` prints the diffs.

use std::collections::HashMap;
use std::path::PathBuf;

use dap_runtime::model::{DapPose, NamedTensor, Window};
use dap_runtime::ops::gemm::{self, Backend};
use dap_runtime::{Tensor, Weights};

/// ~14x the largest measured: 1.47e-6 (tiny_rot inertial, both backends; poses 8.0e-7), on
/// AMD EPYC Zen 4. Was 1e-4 * max(1, |want|), 100x the measured error and on the poses
/// (|want| ~5e-3) an absolute bound: 2 % of a typical value.
const TOL: f64 = 2e-5;
const FIXTURES: [&str; 5] = ["tiny_vig", "tiny_vi", "tiny_nodta", "tiny_rot", "tiny_fuse"];

fn fixture_path(file: &str) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(file);
    if !path.exists() {
        panic!(
            "fixture {} is missing: run `.venv/bin/python -m dap.export --write-test-fixtures` from the repository root",
            path.display()
        );
    }
    path
}

/// Largest |got - want| / max(|want|, rms(want)): relative where |want| is large, relative
/// to the tensor's scale near zero (NaN vs NaN equal, NaN vs number infinite).
fn rel_diff(got: impl Iterator<Item = f64>, want: &[f64]) -> f64 {
    // An all-zero reference leaves plain |d| (MIN_POSITIVE keeps 0 / 0 out).
    let floor = (want.iter().map(|w| w * w).sum::<f64>() / want.len().max(1) as f64).sqrt().max(f64::MIN_POSITIVE);
    got.zip(want)
        .map(|(g, &w)| {
            if g.is_nan() && w.is_nan() {
                0.0
            } else if g.is_nan() || w.is_nan() {
                f64::INFINITY
            } else {
                (g - w).abs() / w.abs().max(floor)
            }
        })
        .fold(0.0, f64::max)
}

struct Golden {
    weights: Weights,
}

impl Golden {
    fn open(name: &str) -> Self {
        let weights = Weights::open_any(fixture_path(&format!("golden_{name}.safetensors"))).unwrap_or_else(|e| panic!("{e}"));
        Self { weights }
    }
    fn f32(&self, name: &str) -> Tensor {
        self.weights.get_any(name).unwrap_or_else(|e| panic!("{e}"))
    }
    fn has(&self, name: &str) -> bool {
        self.weights.contains(name)
    }
}

/// Runs fixture `name`, loaded on `backend`, and compares every golden tensor; returns
/// (name, diff) per tensor.
fn run_fixture(name: &str, backend: Backend) -> Vec<(String, f64)> {
    let model = gemm::with_backend(backend, || DapPose::load(fixture_path(&format!("model_{name}.safetensors")))).unwrap_or_else(|e| panic!("{name}: {e}"));
    // The model is in that backend's form (the forward below runs outside with_backend:
    // each op keeps the backend it was built with): portable convs keep their dense weight.
    let v = &model.visual;
    for (conv, layer) in [(&v.conv1, "conv1"), (&v.conv3_1, "conv3_1"), (&v.conv6, "conv6")] {
        assert_eq!(conv.weight().is_some(), backend == Backend::Portable, "{name} {backend:?}: visual.{layer} is not in the backend's form");
    }
    assert_eq!(v.fc.backend(), backend, "{name}: visual.fc");
    let g = Golden::open(name);
    let images = g.f32("input.images");
    let imu = g.f32("input.imu");
    let gnss = g.has("input.gnss").then(|| g.f32("input.gnss"));
    let (valid, _) = g.weights.get_bool("input.imu_valid").unwrap_or_else(|e| panic!("{e}"));
    let pair_dt = g.has("input.pair_dt").then(|| g.f32("input.pair_dt").into_data());
    let gnss_cam = g.has("input.gnss_cam").then(|| g.f32("input.gnss_cam").into_data());
    let gnss_cam_log_var = g.has("input.gnss_cam_log_var").then(|| g.f32("input.gnss_cam_log_var").into_data());
    let out = model
        .forward_full(&images, &imu, gnss.as_ref(), Some(&valid), pair_dt.as_deref(), gnss_cam.as_deref(), gnss_cam_log_var.as_deref())
        .unwrap_or_else(|e| panic!("{name}: forward: {e}"));
    let named: HashMap<String, NamedTensor> = out.named().into_iter().collect();

    let mut diffs = Vec::new();
    let golden_outputs: Vec<String> = g.weights.names().into_iter().filter(|n| !n.starts_with("input.")).collect();
    for gname in &golden_outputs {
        let got = named.get(gname).unwrap_or_else(|| panic!("{name}: the runtime does not produce golden tensor {gname}"));
        let want_shape = g.weights.shape_of(gname).map(<[usize]>::to_vec).unwrap_or_default();
        assert_eq!(got.shape(), want_shape.as_slice(), "{name}: {gname} shape");
        let d = match got {
            NamedTensor::F32(t) => {
                let want: Vec<f64> = g.f32(gname).data().iter().map(|&v| v as f64).collect();
                rel_diff(t.data().iter().map(|&v| v as f64), &want)
            }
            NamedTensor::F64(v, _) => {
                let (want, _) = g.weights.get_f64(gname).unwrap_or_else(|e| panic!("{e}"));
                rel_diff(v.iter().copied(), &want)
            }
            NamedTensor::I64(v, _) => {
                let (want, _) = g.weights.get_i64(gname).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(v, &want, "{name}: {gname} (argmax indices) differ");
                0.0
            }
        };
        println!("{name:<11} {:<8} {gname:<22} {d:.3e}", backend.name());
        assert!(d <= TOL, "{name} ({backend:?}): {gname} differs by {d:e} (> {TOL:e}, relative to max(|ref|, rms(ref)))");
        diffs.push((gname.clone(), d));
    }
    // Everything the runtime names must be in the golden file too (same naming scheme).
    for key in named.keys() {
        assert!(golden_outputs.contains(key), "{name}: the runtime produces {key}, which the golden file lacks");
    }
    diffs
}

#[test]
fn fixtures_match_pytorch() {
    let backends = gemm::available_backends();
    assert!(backends.contains(&Backend::Portable));
    if !backends.contains(&Backend::Avx512) {
        dap_runtime::test_support::skip("model_golden::fixtures_match_pytorch (AVX-512 backend)", "no AVX-512F on this CPU: the portable backend only");
    }
    for backend in backends {
        for name in FIXTURES {
            let diffs = run_fixture(name, backend);
            assert!(diffs.len() >= 10, "{name} ({backend:?}): only {} golden tensors compared", diffs.len());
        }
    }
}

#[test]
fn fixture_masks_matter() {
    // The fixtures are drawn so that ignoring imu_valid changes at least one argmax: the
    // runtime must agree with the golden argmax only with the mask applied.
    let model = DapPose::load(fixture_path("model_tiny_vig.safetensors")).unwrap();
    let g = Golden::open("tiny_vig");
    let gnss = g.f32("input.gnss");
    let out = model.forward(&g.f32("input.images"), &g.f32("input.imu"), Some(&gnss), None).unwrap();
    let (want, _) = g.weights.get_i64("dta_v.argmax").unwrap();
    let (want_g, _) = g.weights.get_i64("dta_g.argmax").unwrap();
    let got: Vec<i64> = out.shift_v().unwrap().iter().map(|&i| i as i64).collect();
    let got_g: Vec<i64> = out.shift_g().unwrap().iter().map(|&i| i as i64).collect();
    assert!(got != want || got_g != want_g, "unmasked argmax equals the masked golden one: the fixture does not test the mask");
}

#[test]
fn stages_equal_forward() {
    // The stage-wise API (what a stream runtime will call) gives the forward's numbers,
    // pair by pair for the encoders and the DTA.
    let model = DapPose::load(fixture_path("model_tiny_vig.safetensors")).unwrap();
    let g = Golden::open("tiny_vig");
    let (images, imu, gnss) = (g.f32("input.images"), g.f32("input.imu"), g.f32("input.gnss"));
    let (valid, _) = g.weights.get_bool("input.imu_valid").unwrap();
    let pair_dt = g.f32("input.pair_dt").into_data();
    let full = model.forward_timed(&images, &imu, Some(&gnss), Some(&valid), Some(&pair_dt)).unwrap();
    let (b, s) = (images.shape()[0], images.shape()[1]);
    let n = s - 1;
    let j = model.num_candidates();
    // visual, one pair at a time
    for bi in 0..b {
        let seq = images.get0(bi).unwrap();
        for k in 0..n {
            let fa = seq.get0(k).unwrap();
            let fb = seq.get0(k + 1).unwrap();
            let f = model.encode_visual_pair(&fa, &fb).unwrap();
            let want = full.visual.get0(bi).unwrap().get0(k).unwrap();
            assert!(f.max_abs_diff(&want).unwrap() <= 1e-6, "visual pair ({bi}, {k})");
        }
    }
    // inertial of one pair's candidates
    let pair_imu = imu.get0(1).unwrap().get0(2).unwrap(); // (J, L, 6)
    let fi = model.encode_inertial(&pair_imu).unwrap();
    let want = full.inertial.get0(1).unwrap().get0(2).unwrap();
    assert!(fi.max_abs_diff(&want).unwrap() <= 1e-6);
    // DTA of one pair (N = 1)
    let f_v = full.visual.narrow(1, 3, 1).unwrap();
    let f_i = full.inertial.narrow(1, 3, 1).unwrap();
    let f_g = full.gnss.as_ref().unwrap().narrow(1, 3, 1).unwrap();
    let v1: Vec<bool> = (0..b).flat_map(|bi| valid[(bi * n + 3) * j..(bi * n + 4) * j].to_vec()).collect();
    let al = model.align(&f_v, &f_i, Some(&f_g), Some(&v1), None).unwrap();
    let sv = full.shift_v().unwrap();
    // this fixture scores pairs with the window context: a pair alone is its own context,
    // so its raw similarity is the one of the full window's first pair only
    assert_eq!(model.dta_v.as_ref().unwrap().context, dap_runtime::model::config::DtaContext::Window);
    let raw = full.alignment.dta_v.as_ref().unwrap();
    for bi in 0..b {
        let one = al.dta_v.as_ref().unwrap().sim.get0(bi).unwrap();
        let first = model.align(&full.visual.narrow(1, 0, 1).unwrap(), &full.inertial.narrow(1, 0, 1).unwrap(), Some(&f_g),
            Some(&(0..b).flat_map(|x| valid[(x * n) * j..(x * n + 1) * j].to_vec()).collect::<Vec<_>>()), None).unwrap();
        assert_eq!(first.dta_v.as_ref().unwrap().shift[bi], sv[bi * n], "pair 0 of the window is its own context");
        assert_eq!(one.shape(), &[1, j]);
    }
    // the window context from the per-pair similarities gives the forward's similarities
    let mut pair_sims = Vec::new();
    for bi in 0..b {
        for k in 0..n {
            let fv = full.visual.get0(bi).unwrap().get0(k).unwrap();
            let fik = full.inertial.get0(bi).unwrap().get0(k).unwrap();
            let flags = &valid[(bi * n + k) * j..(bi * n + k + 1) * j];
            pair_sims.extend_from_slice(model.align_pair(&fv, &fik, flags, None).unwrap().unwrap().sim.data());
        }
    }
    let ctx = dap_runtime::model::dta::window_context(&dap_runtime::Tensor::new(pair_sims, &[b, n, j]).unwrap(), Some(&valid)).unwrap();
    assert!(ctx.max_abs_diff(&raw.sim).unwrap() <= 1e-6);
    assert_eq!(model.dta_v.as_ref().unwrap().select(&ctx, Some(&valid)).unwrap(), sv);
    // the stream's steps, one pair / one window at a time, give the forward's numbers
    let l = model.config.imu_window();
    assert_eq!(model.encoded_shifts().len(), j);
    for bi in 0..b {
        for k in 0..n {
            let cand = imu.get0(bi).unwrap().get0(k).unwrap(); // (J, L, 6)
            let fi = model.encode_imu_candidates(&cand).unwrap();
            assert!(fi.max_abs_diff(&full.inertial.get0(bi).unwrap().get0(k).unwrap()).unwrap() <= 1e-6);
            let flags = &valid[(bi * n + k) * j..(bi * n + k + 1) * j];
            let fv = full.visual.get0(bi).unwrap().get0(k).unwrap();
            let fik = full.inertial.get0(bi).unwrap().get0(k).unwrap();
            let a = model.align_pair(&fv, &fik, flags, None).unwrap().unwrap();
            assert_eq!(a.sim.shape(), &[1, 1, j], "align_pair ({bi}, {k})");
        }
    }
    assert!(model.encode_imu_candidates(&imu.get0(0).unwrap()).is_err(), "(N, J, L, 6) is not one pair's candidates");
    assert!(model.align_pair(&full.visual.get0(0).unwrap().get0(0).unwrap(), &full.inertial.get0(0).unwrap().get0(0).unwrap(), &[true], None).is_err());
    let branch = model.align_gnss(&full.inertial, &gnss, Some(&valid)).unwrap();
    let sg = full.shift_g().unwrap();
    assert_eq!(branch.alignment.as_ref().unwrap().shift, sg);
    assert_eq!(branch.features.as_ref().unwrap().max_abs_diff(full.gnss.as_ref().unwrap()).unwrap(), 0.0);
    let sel = model.select(&full.inertial, &imu, sv, Some(sg)).unwrap();
    assert_eq!(sel.align_v.max_abs_diff(&full.alignment.align_v).unwrap(), 0.0);
    assert_eq!(sel.align_g.as_ref().unwrap().max_abs_diff(full.alignment.align_g_or_v()).unwrap(), 0.0);
    assert_eq!(sel.imu.shape(), &[b, n, l, 6]);
    for (p, &i) in sv.iter().enumerate() {
        let want = &imu.data()[(p * j + i) * l * 6..(p * j + i + 1) * l * 6];
        assert_eq!(&sel.imu.data()[p * l * 6..(p + 1) * l * 6], want, "raw window of pair {p}");
    }
    // fuse + decode on the window
    let window = Window {
        visual: &full.visual,
        gnss_features: full.gnss.as_ref(),
        align_v: &sel.align_v,
        align_g: sel.align_g.as_ref().unwrap(),
        imu: &sel.imu,
        gnss: Some(&gnss),
        pair_dt: Some(&pair_dt),
        gnss_cam: None,
        gnss_cam_log_var: None,
    };
    let bcf = model.fuse(&window).unwrap();
    assert_eq!(bcf.fused.max_abs_diff(&full.bcf.fused).unwrap(), 0.0);
    assert_eq!(model.decode(&window, &bcf.fused).unwrap().max_abs_diff(&full.pose).unwrap(), 0.0);
    // the decode step checks the window inputs it reads
    let short_imu = sel.imu.narrow(2, 0, l - 1).unwrap();
    let e = model.decode(&Window { imu: &short_imu, ..window }, &bcf.fused).unwrap_err().to_string();
    assert!(e.contains("window imu"), "{e}");
    let e = model.decode(&Window { gnss: None, ..window }, &bcf.fused).unwrap_err().to_string();
    assert!(e.contains("gnss rows are required"), "{e}");
}

#[test]
fn causal_prefix_gives_the_same_poses() {
    // All sequence attention is causal and the decoder left-padded: a window cut after
    // pair k gives the first k poses unchanged.
    let model = DapPose::load(fixture_path("model_tiny_vi.safetensors")).unwrap();
    let g = Golden::open("tiny_vi");
    let (images, imu) = (g.f32("input.images"), g.f32("input.imu"));
    let (valid, _) = g.weights.get_bool("input.imu_valid").unwrap();
    let full = model.forward(&images, &imu, None, Some(&valid)).unwrap();
    let n = images.shape()[1] - 1;
    let j = model.num_candidates();
    let k = 4;
    let out = model
        .forward(&images.narrow(1, 0, k + 1).unwrap(), &imu.narrow(1, 0, k).unwrap(), None, Some(&valid[..k * j]))
        .unwrap();
    let want = full.pose.narrow(1, 0, k).unwrap();
    let d = out.pose.max_abs_diff(&want).unwrap();
    assert!(d <= 1e-5, "prefix poses differ by {d} (N = {n}, prefix {k})");
}

#[test]
fn forward_shape_errors_are_results() {
    let model = DapPose::load(fixture_path("model_tiny_vig.safetensors")).unwrap();
    let g = Golden::open("tiny_vig");
    let (images, imu, gnss) = (g.f32("input.images"), g.f32("input.imu"), g.f32("input.gnss"));
    let (valid, _) = g.weights.get_bool("input.imu_valid").unwrap();
    let err = |r: dap_runtime::Result<dap_runtime::model::Output>| r.err().map(|e| e.to_string()).unwrap_or_default();
    // wrong image size
    let small = images.narrow(3, 0, 10).unwrap();
    assert!(err(model.forward(&small, &imu, Some(&gnss), Some(&valid))).contains("visual"));
    // wrong J
    let few = imu.narrow(2, 0, 3).unwrap();
    assert!(err(model.forward(&images, &few, Some(&gnss), Some(&valid))).contains("candidates"));
    // imu_valid of the wrong length
    assert!(err(model.forward(&images, &imu, Some(&gnss), Some(&valid[1..]))).contains("imu_valid"));
    // gnss missing / mis-shaped
    assert!(err(model.forward(&images, &imu, None, Some(&valid))).contains("gnss is required"));
    let g1 = gnss.narrow(1, 0, 2).unwrap();
    assert!(err(model.forward(&images, &imu, Some(&g1), Some(&valid))).contains("gnss"));
    // one frame only
    let one = images.narrow(1, 0, 1).unwrap();
    assert!(err(model.forward(&one, &imu, Some(&gnss), Some(&valid))).contains("S >= 2"));
    // imu with the wrong window length
    let short = imu.narrow(3, 0, 5).unwrap();
    assert!(err(model.forward(&images, &short, Some(&gnss), Some(&valid))).contains("imu"));
}

#[test]
fn camera_frame_gnss_input() {
    // tiny_fuse (gnss.frame "camera"): the GNSS encoder reads (gnss_cam, |gnss_cam|), zeroed
    // on pairs whose GNSS row has norm 0 (pair 2 of the golden), not the ENU rows.
    let model = DapPose::load(fixture_path("model_tiny_fuse.safetensors")).unwrap();
    assert!(model.gnss_in_camera_frame() && model.dta_g.is_none() && model.config.needs_gnss_cam());
    let g = Golden::open("tiny_fuse");
    let (gnss, cam) = (g.f32("input.gnss"), g.f32("input.gnss_cam").into_data());
    let want = g.f32("gnss");
    let n = gnss.shape()[1];
    let rows = model.gnss_encoder_input(&gnss, Some(&cam)).unwrap();
    assert_eq!(rows.shape(), gnss.shape());
    let mut outages = 0;
    for k in 0..n {
        let (r, c) = (&rows.data()[k * 4..k * 4 + 4], &cam[k * 3..k * 3 + 3]);
        if gnss.data()[k * 4 + 3] > 0.0 {
            assert_eq!(&r[..3], c, "pair {k}");
            assert!((r[3] - (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()).abs() <= 1e-6, "pair {k}");
        } else {
            assert_eq!(r, &[0.0; 4], "pair {k} has no fix");
            outages += 1;
        }
    }
    assert_eq!(outages, 1, "the golden's outage pair lies inside the window");
    let d = model.encode_gnss(&rows).unwrap().max_abs_diff(&want).unwrap();
    assert!(d <= 1e-5, "camera rows: {d}");
    // the ENU rows, or camera steps not zeroed on the outage, give other features
    assert!(model.encode_gnss(&gnss).unwrap().max_abs_diff(&want).unwrap() > 1e-2);
    let unmasked: Vec<f32> = cam.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()]).collect();
    let unmasked = Tensor::new(unmasked, gnss.shape()).unwrap();
    assert!(model.encode_gnss(&unmasked).unwrap().max_abs_diff(&want).unwrap() > 1e-2);
    assert!(model.gnss_encoder_input(&gnss, None).unwrap_err().to_string().contains("camera-frame"));
    assert!(model.gnss_encoder_input(&gnss, Some(&cam[3..])).is_err());
    // an ENU model's encoder reads the rows as given
    let enu = DapPose::load(fixture_path("model_tiny_rot.safetensors")).unwrap();
    assert!(!enu.gnss_in_camera_frame());
    assert_eq!(enu.gnss_encoder_input(&gnss, None).unwrap(), gnss);

    // without gnss_cam the window's own steps (from the selected candidates' gyro) feed the
    // encoder and the prior
    let (images, imu) = (g.f32("input.images"), g.f32("input.imu"));
    let (valid, _) = g.weights.get_bool("input.imu_valid").unwrap();
    let pair_dt = g.f32("input.pair_dt").into_data();
    let out = model.forward_full(&images, &imu, Some(&gnss), Some(&valid), Some(&pair_dt), None, None).unwrap();
    let sel = model.select(&out.inertial, &imu, out.shift_v().unwrap(), None).unwrap();
    let own = model.window_gnss_cam(&sel.imu, Some(&pair_dt), &gnss).unwrap();
    assert_eq!(own.len(), n * 3);
    let own_rows = model.gnss_encoder_input(&gnss, Some(&own)).unwrap();
    assert_eq!(out.gnss.as_ref().unwrap().max_abs_diff(&model.encode_gnss(&own_rows).unwrap()).unwrap(), 0.0);
    let given = model.forward_full(&images, &imu, Some(&gnss), Some(&valid), Some(&pair_dt), Some(&own), None).unwrap();
    assert_eq!(given.pose.max_abs_diff(&out.pose).unwrap(), 0.0, "the window's own steps are what the forward used");
    assert!(given.gnss.as_ref().unwrap().max_abs_diff(&want).unwrap() > 1e-3, "the golden's gnss_cam differs from the window's own");
}
