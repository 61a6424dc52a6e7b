//! Tolerance suite of the bf16 path (docs/RUNTIME.md, "bf16"): the committed fixtures
//! (tests/fixtures/model_<name>.safetensors + golden_<name>.safetensors) loaded with
//! `Precision::Bf16` against the same model in fp32 and against PyTorch's golden tensors.
//!
//! Documented bounds, per golden tensor, with d = |bf16 - ref| and r = max(1, |ref|):
//! - max d / r <= `MAX_REL` = 2e-2 and ||bf16 - ref|| / ||ref|| <= `REL_L2` = 1e-2;
//! - DTA argmax indices equal (the fixtures' inputs are drawn with unambiguous maxima).
//!
//! Skips, saying so, on a CPU without AVX512-BF16 (the flag is refused there).

use std::collections::HashMap;
use std::path::PathBuf;

use dap_runtime::model::{DapPose, NamedTensor};
use dap_runtime::ops::gemm::{self, bf16, Precision};
use dap_runtime::Weights;

const MAX_REL: f64 = 2e-2;
const REL_L2: f64 = 1e-2;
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

/// (max d / r, relative L2) of `got` against `want`.
fn diffs(got: &[f64], want: &[f64]) -> (f64, f64) {
    let max_rel = got.iter().zip(want).map(|(g, w)| (g - w).abs() / w.abs().max(1.0)).fold(0.0, f64::max);
    let num = got.iter().zip(want).map(|(g, w)| (g - w) * (g - w)).sum::<f64>().sqrt();
    let den = want.iter().map(|w| w * w).sum::<f64>().sqrt();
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
            for (what, want) in [("fp32", values(ta)), ("PyTorch", want_torch)] {
                let (m, l2) = diffs(&got, &want);
                assert!(m <= MAX_REL && l2 <= REL_L2, "{name}: {key}: bf16 vs {what}: max rel {m:.3e} (bound {MAX_REL:e}), rel L2 {l2:.3e} (bound {REL_L2:e})");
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
