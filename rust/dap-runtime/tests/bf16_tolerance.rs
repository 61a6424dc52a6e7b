//! Tolerance suite of the bf16 path (docs/RUNTIME.md, "bf16"): the committed fixtures
//! (tests/fixtures/model_<name>.safetensors + golden_<name>.safetensors) loaded with
//! `Precision::Bf16` against the same model in fp32 and against PyTorch's golden tensors.
//!
//! Bounds per group of golden tensors ([`BOUNDS`]), with d = |bf16 - ref| and the tensor's
//! scale s = rms(ref): max d / max(|ref|, s) (relative where |ref| is large, relative to the
//! tensor's scale near zero: the poses have a median |ref| of 5e-3, where max(1, |ref|) would
//! make a relative bound an absolute one 200x looser) and ||bf16 - ref|| / ||ref||; DTA argmax
//! indices equal (the fixtures' inputs are drawn with unambiguous maxima). Every golden tensor
//! must belong to a group. The bounds are ~15x the largest value measured over the fixtures
//! and both references (written next to each), on AMD EPYC Zen 4 (AVX512-BF16 kernel, no AMX):
//! `cargo test --release -p dap-runtime --test bf16_tolerance -- --nocapture` prints them.
//!
//! Skips, saying so, on a CPU without AVX512-BF16 (the flag is refused there).

use std::collections::HashMap;
use std::path::PathBuf;

use dap_runtime::model::{DapPose, NamedTensor};
use dap_runtime::ops::gemm::{self, bf16, Precision};
use dap_runtime::Weights;

/// Golden tensors (exact names, or prefixes ending in '.') with their bounds.
struct Bound {
    names: &'static [&'static str],
    /// max d / max(|ref|, rms(ref))
    max_rel: f64,
    /// ||bf16 - ref|| / ||ref||
    rel_l2: f64,
}

const BOUNDS: [Bound; 4] = [
    // The output of the bf16 convs. Measured 1.38e-4 / 7.29e-5 (tiny_vig, both references).
    Bound { names: &["visual"], max_rel: 2e-3, rel_l2: 1e-3 },
    // Features computed from the visual ones (fp32 ops, bf16-rounded input). Measured
    // 6.30e-5 / 3.65e-5 (tiny_vig step.bcf.self_v).
    Bound { names: &["dta_v.sim", "bcf.fused", "step."], max_rel: 1e-3, rel_l2: 5e-4 },
    // Poses and the decoder's output. Measured 2.56e-5 (tiny_vi poses) / 1.01e-5 (tiny_vi
    // decoder.pose).
    Bound { names: &["poses", "decoder.pose", "prior"], max_rel: 4e-4, rel_l2: 2e-4 },
    // Outside the visual branch: bit-equal to fp32 (measured 0), fp32-level against PyTorch.
    // Measured 1.04e-6 (tiny_vi inertial) / 3.12e-7 (tiny_vi align_v).
    Bound { names: &["inertial", "gnss", "align_v", "align_g", "dta_g.sim"], max_rel: 2e-5, rel_l2: 5e-6 },
];

fn bound_of(key: &str) -> &'static Bound {
    BOUNDS
        .iter()
        .find(|b| b.names.iter().any(|n| if n.ends_with('.') { key.starts_with(n) } else { key == *n }))
        .unwrap_or_else(|| panic!("golden tensor {key} has no bound: measure it and add it to BOUNDS"))
}
const FIXTURES: [&str; 3] = ["tiny_vig", "tiny_vi", "tiny_nodta"];

fn fixture(file: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(file)
}

fn values(t: &NamedTensor) -> Vec<f64> {
    match t {
        NamedTensor::F32(t) => t.data().iter().map(|&v| v as f64).collect(),
        NamedTensor::F64(v, _) => v.clone(),
        NamedTensor::I64(v, _) => v.iter().map(|&i| i as f64).collect(),
    }
}

/// (max d / max(|ref|, rms(ref)), relative L2) of `got` against `want`; NaN anywhere is
/// infinitely far.
fn diffs(got: &[f64], want: &[f64]) -> (f64, f64) {
    let den = want.iter().map(|w| w * w).sum::<f64>().sqrt();
    // The scale floor; an all-zero reference leaves plain |d| (MIN_POSITIVE keeps 0 / 0 out).
    let floor = (den / (want.len().max(1) as f64).sqrt()).max(f64::MIN_POSITIVE);
    let far = |g: f64, w: f64| if g.is_nan() || w.is_nan() { f64::INFINITY } else { (g - w).abs() };
    let max_rel = got.iter().zip(want).map(|(&g, &w)| far(g, w) / w.abs().max(floor)).fold(0.0, f64::max);
    let num = got.iter().zip(want).map(|(&g, &w)| far(g, w).powi(2)).sum::<f64>().sqrt();
    (max_rel, if den > 0.0 { num / den } else { num })
}

#[test]
fn bf16_matches_fp32_and_pytorch_within_bounds() {
    if let Err(e) = Precision::Bf16.check() {
        dap_runtime::test_support::skip("bf16_tolerance::bf16_matches_fp32_and_pytorch_within_bounds", &e.to_string());
        return;
    }
    eprintln!("bf16 kernel: {:?} ({})", bf16::kernel(), bf16::cpu_summary());
    for name in FIXTURES {
        let path = fixture(&format!("model_{name}.safetensors"));
        let fp32 = DapPose::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        let low = gemm::with_precision(Precision::Bf16, || DapPose::load(&path)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(low.visual.conv1.precision(), Precision::Bf16, "{name}: the visual convs must be bf16");
        let g = Weights::open_any(fixture(&format!("golden_{name}.safetensors"))).unwrap_or_else(|e| panic!("{e}"));
        let get = |n: &str| g.get_any(n).unwrap_or_else(|e| panic!("{e}"));
        let gnss = g.contains("input.gnss").then(|| get("input.gnss"));
        let (valid, _) = g.get_bool("input.imu_valid").unwrap_or_else(|e| panic!("{e}"));
        let pair_dt = g.contains("input.pair_dt").then(|| get("input.pair_dt").into_data());
        let run = |m: &DapPose| -> HashMap<String, NamedTensor> {
            m.forward_timed(&get("input.images"), &get("input.imu"), gnss.as_ref(), Some(&valid), pair_dt.as_deref())
                .unwrap_or_else(|e| panic!("{name}: {e}"))
                .named()
                .into_iter()
                .collect()
        };
        let (a, b) = (run(&fp32), run(&low));
        let mut compared = 0;
        for (key, tb) in &b {
            let ta = &a[key];
            if let (NamedTensor::I64(x, _), NamedTensor::I64(y, _)) = (ta, tb) {
                assert_eq!(x, y, "{name}: {key} (argmax) differs between bf16 and fp32");
                let (want, _) = g.get_i64(key).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(y, &want, "{name}: {key} (argmax) differs from PyTorch");
                continue;
            }
            let got = values(tb);
            let want_torch: Vec<f64> = match g.dtype_of(key).as_deref() {
                Some("F64") => g.get_f64(key).unwrap_or_else(|e| panic!("{e}")).0,
                _ => get(key).data().iter().map(|&v| v as f64).collect(),
            };
            let bound = bound_of(key);
            assert_eq!(got.len(), want_torch.len(), "{name}: {key}: length");
            for (what, want) in [("fp32", values(ta)), ("PyTorch", want_torch)] {
                let (m, l2) = diffs(&got, &want);
                println!("{name:<11} {key:<22} bf16 vs {what:<7} max rel {m:.3e} (bound {:.0e})  rel L2 {l2:.3e} (bound {:.0e})", bound.max_rel, bound.rel_l2);
                assert!(m <= bound.max_rel && l2 <= bound.rel_l2, "{name}: {key}: bf16 vs {what}: max rel {m:.3e} (bound {:e}), rel L2 {l2:.3e} (bound {:e})", bound.max_rel, bound.rel_l2);
            }
            compared += 1;
        }
        assert!(compared >= 10, "{name}: only {compared} tensors compared");
    }
}

#[test]
fn precision_names_and_refusals() {
    assert_eq!(Precision::parse("fp32").map(|p| p.name()).ok(), Some("fp32"));
    let bad = Precision::parse("fp16").err().map(|e| e.to_string()).unwrap_or_default();
    assert!(bad.contains("fp16") && bad.contains("bf16"), "{bad}");
    match bf16::kernel() {
        Some(_) => assert_eq!(Precision::parse("BF16").ok(), Some(Precision::Bf16)),
        None => {
            let e = Precision::parse("bf16").err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains("AVX512-BF16") && e.contains("use fp32"), "{e}");
            let load = gemm::with_precision(Precision::Bf16, || DapPose::load(fixture("model_tiny_vig.safetensors")));
            assert!(load.is_err(), "a bf16 load must be refused without AVX512-BF16");
        }
    }
}
