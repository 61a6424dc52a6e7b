//! The stream engine against the offline evaluator: tests/fixtures/stream_tiny_rot/kitti (a
//! fabricated KITTI-layout sequence) run through `KittiSource` and `Engine` (as `dap-pose run
//! --input ROOT --sequence 00` does) with the committed model_tiny_rot fixture, compared with
//! what `dap.evaluate.predict_sequence` (PyTorch) computed on the same files, stored in
//! tests/fixtures/stream_tiny_rot.safetensors by scripts/make_stream_golden.py. Unlike
//! stream_engine.rs, whose reference is assembled from the runtime's own parts, nothing on the
//! reference side here is Rust.
//!
//! Bounds from the measured differences (`cargo test --release -p dap-runtime --test
//! stream_evaluator -- --nocapture` prints them): see `TOL_RELATIVE` and `TOL_POSE`. Shifts
//! must be equal except where the evaluator's best and second-best valid score were within
//! `TIE` (float noise may flip such a tie; at most 2 flips, as tests/test_stream.py allows).

use std::path::PathBuf;

use dap_runtime::input::{KittiOptions, KittiSource};
use dap_runtime::ops::gemm::{self, Backend};
use dap_runtime::stream::{Engine, EngineOptions, FrameOutput};
use dap_runtime::{DapPose, Weights};

/// Max |relative pose component| difference (rad, m): ~20x the measured 8.9e-8 (both
/// backends, AMD EPYC Zen 4; the relative poses are ~1e-2..1).
const TOL_RELATIVE: f64 = 2e-6;
/// Max |absolute pose entry| difference after aligning at frame 0: ~15x the measured 1.3e-7.
const TOL_POSE: f64 = 2e-6;
const TIE: f64 = 1e-6;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures")
}

/// The fixture models with an evaluator stream fixture (scripts/make_stream_golden.py NAMES):
/// tiny_fuse adds the camera-frame GNSS input and the differenced corrections the engine
/// carries from window to window; tiny_eskf its weights with prior.camera_step "eskf" on a
/// 100-frame sequence whose stream filter starts at pair 61 (model::ins::EskfFrame).
const NAMES: [&str; 3] = ["tiny_rot", "tiny_fuse", "tiny_eskf"];

/// The engine's outputs on the fixture sequence of `name`, the model loaded on `backend`.
fn run_engine(name: &str, backend: Backend) -> Vec<FrameOutput> {
    let model = gemm::with_backend(backend, || DapPose::load(fixtures().join(format!("model_{name}.safetensors")))).unwrap_or_else(|e| panic!("{e}"));
    let src = KittiSource::open(&fixtures().join(format!("stream_{name}/kitti")), "00", &KittiOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let mut engine = Engine::new(&model, EngineOptions::default());
    let mut out = Vec::new();
    for event in src.events() {
        let event = event.unwrap_or_else(|e| panic!("input: {e}"));
        out.extend(engine.push(&event).unwrap_or_else(|e| panic!("engine: {e}")));
    }
    out.extend(engine.finish().unwrap_or_else(|e| panic!("engine finish: {e}")));
    out
}

#[test]
fn engine_matches_the_python_evaluator() {
    for name in NAMES {
        let g = Weights::open_any(fixtures().join(format!("stream_{name}.safetensors"))).unwrap_or_else(|e| panic!("{e}"));
        for backend in gemm::available_backends() {
            println!("{name}:");
            compare(backend, &run_engine(name, backend), &g);
        }
    }
}

fn compare(backend: Backend, out: &[FrameOutput], g: &Weights) {
    let f64s = |n: &str| g.get_f64(n).unwrap_or_else(|e| panic!("{n}: {e}")).0;
    let want_rel: Vec<f64> = g.get_any("relative").unwrap_or_else(|e| panic!("{e}")).data().iter().map(|&v| v as f64).collect();
    let want_poses = f64s("poses");
    let pairs = want_rel.len() / 6;
    assert!(pairs >= 20, "the fixture has {pairs} pairs");
    assert_eq!(out.iter().map(|f| f.frame).collect::<Vec<_>>(), (0..=pairs).collect::<Vec<_>>(), "one output per frame, in order");
    assert!(out[0].relative.is_none());

    // relative poses per pair
    let mut d_rel = 0.0f64;
    for (k, f) in out[1..].iter().enumerate() {
        let got = f.relative.unwrap_or_else(|| panic!("pair {k} has no relative pose"));
        for c in 0..6 {
            d_rel = d_rel.max((got[c] as f64 - want_rel[k * 6 + c]).abs());
        }
    }
    // shifts: equal, except near ties
    let mut flips = 0;
    for (key, margins) in [("shift_v", f64s("margin_v")), ("shift_g", f64s("margin_g"))] {
        let want = f64s(key);
        for (k, f) in out[1..].iter().enumerate() {
            let got = if key == "shift_v" { f.shift_v } else { f.shift_g };
            let same = match got {
                Some(s) => s as f64 == want[k],
                None => want[k].is_nan(),
            };
            if !same {
                assert!(margins[k] < TIE, "{key} of pair {k}: engine {got:?}, evaluator {} (margin {:e})", want[k], margins[k]);
                flips += 1;
            }
        }
    }
    assert!(flips <= 2, "{flips} near ties flipped");
    // the trajectory, aligned at frame 0 to the evaluator's start
    let start = nalgebra::Matrix4::from_row_slice(&want_poses[..16]);
    let mut d_pose = 0.0f64;
    for (i, f) in out.iter().enumerate() {
        let got = start * f.pose.to_homogeneous();
        let want = nalgebra::Matrix4::from_row_slice(&want_poses[i * 16..(i + 1) * 16]);
        d_pose = d_pose.max((got - want).abs().max());
    }
    // decoder.covariance: each pair's log-variances, and the absolute covariances the engine
    // propagates against dap.uncertainty.propagate on the evaluator's trajectory
    if g.contains("log_var") {
        let want_lv = f64s("log_var");
        let want_cov = f64s("covariance");
        let (mut d_lv, mut d_cov) = (0.0f64, 0.0f64);
        for (i, f) in out.iter().enumerate() {
            let cov = f.covariance.unwrap_or_else(|| panic!("frame {i} has no covariance"));
            let want = &want_cov[i * 36..(i + 1) * 36];
            let scale = want.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
            for (a, b) in cov.iter().zip(want) {
                d_cov = d_cov.max((a - b).abs() / scale);
            }
            if i > 0 {
                let lv = f.log_var.unwrap_or_else(|| panic!("pair {} has no log-variances", i - 1));
                for c in 0..6 {
                    d_lv = d_lv.max((lv[c] as f64 - want_lv[(i - 1) * 6 + c]).abs());
                }
            }
        }
        println!("{backend:?}: log_var max |d| {d_lv:.3e}, covariance max relative |d| {d_cov:.3e}");
        assert!(d_lv <= TOL_RELATIVE, "{backend:?}: log-variances differ by {d_lv:e}");
        assert!(d_cov <= 1e-5, "{backend:?}: covariances differ by {d_cov:e} of their largest entry");
    } else {
        assert!(out.iter().all(|f| f.log_var.is_none() && f.covariance.is_none()), "no covariance head, no covariance");
    }
    println!("{backend:?}: engine vs evaluator over {pairs} pairs: relative max |d| {d_rel:.3e} (bound {TOL_RELATIVE:e}), poses max |d| {d_pose:.3e} (bound {TOL_POSE:e}), {flips} tie flips");
    assert!(d_rel <= TOL_RELATIVE, "{backend:?}: relative poses differ by {d_rel:e}");
    assert!(d_pose <= TOL_POSE, "{backend:?}: poses differ by {d_pose:e}");
}
