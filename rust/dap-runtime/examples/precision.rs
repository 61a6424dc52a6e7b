//! Accuracy of the bf16 path against fp32 on one export (docs/RUNTIME.md, "bf16"):
//!
//! ```text
//! cargo run --release -p dap-runtime --example precision -- MODEL.safetensors GOLDEN.safetensors [--json OUT.json]
//! ```
//!
//! Loads MODEL twice (fp32, bf16), runs the window forward on GOLDEN's inputs
//! (`input.images`, `input.imu`, `input.gnss`, `input.imu_valid`: `python -m dap.export
//! --golden`; the weights need not be GOLDEN's, only the shapes) and prints, per module
//! output of `Output::named`, bf16 vs fp32: the largest |difference|, the largest
//! |difference| / max(1, |fp32|), the relative L2 difference ||bf16 - fp32|| / ||fp32||;
//! for argmax outputs the rate of equal indices. Needs a CPU with AVX512-BF16.

use std::collections::BTreeMap;
use std::time::Instant;

use dap_runtime::model::{DapPose, NamedTensor};
use dap_runtime::ops::gemm::{self, bf16, Precision};
use dap_runtime::Weights;
use serde_json::json;

fn die(msg: impl std::fmt::Display) -> ! {
    eprintln!("precision: {msg}");
    std::process::exit(1);
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut json_out = None;
    if let Some(i) = args.iter().position(|a| a == "--json") {
        json_out = Some(args.get(i + 1).cloned().unwrap_or_else(|| die("--json needs a path")));
        args.drain(i..i + 2);
    }
    let [model_path, golden_path] = args.as_slice() else {
        die("usage: precision MODEL.safetensors GOLDEN.safetensors [--json OUT.json]");
    };
    Precision::Bf16.check().unwrap_or_else(|e| die(e));
    let load = |p: Precision| {
        let t = Instant::now();
        let m = gemm::with_precision(p, || DapPose::load(model_path)).unwrap_or_else(|e| die(e));
        (m, t.elapsed().as_secs_f64())
    };
    let (fp32, load32) = load(Precision::Fp32);
    let (bf, load16) = load(Precision::Bf16);
    let g = Weights::open_any(golden_path).unwrap_or_else(|e| die(e));
    let images = g.get_any("input.images").unwrap_or_else(|e| die(e));
    let imu = g.get_any("input.imu").unwrap_or_else(|e| die(e));
    let gnss = g.contains("input.gnss").then(|| g.get_any("input.gnss").unwrap_or_else(|e| die(e)));
    let valid = g.contains("input.imu_valid").then(|| g.get_bool("input.imu_valid").unwrap_or_else(|e| die(e)).0);
    let run = |m: &DapPose| -> BTreeMap<String, NamedTensor> {
        m.forward(&images, &imu, gnss.as_ref(), valid.as_deref()).unwrap_or_else(|e| die(e)).named().into_iter().collect()
    };
    let (a, b) = (run(&fp32), run(&bf));
    println!("model {model_path}, inputs {golden_path}; cpu: {}; bf16 kernel {:?}", bf16::cpu_summary(), bf16::kernel().map(|k| k.name()));
    println!("load: fp32 {:.3} s, bf16 {:.3} s", load32, load16);
    println!("{:<16} {:>12} {:>12} {:>12}", "output", "max |d|", "max rel", "rel L2");
    let mut report = serde_json::Map::new();
    for (name, ta) in &a {
        let Some(tb) = b.get(name) else { continue };
        let entry = match (ta, tb) {
            (NamedTensor::I64(x, _), NamedTensor::I64(y, _)) => {
                let agree = x.iter().zip(y).filter(|(p, q)| p == q).count() as f64 / x.len().max(1) as f64;
                println!("{name:<16} argmax agreement {agree:.4} ({} of {})", x.iter().zip(y).filter(|(p, q)| p == q).count(), x.len());
                json!({"argmax_agreement": agree, "n": x.len()})
            }
            _ => {
                let (x, y): (Vec<f64>, Vec<f64>) = match (ta, tb) {
                    (NamedTensor::F32(x), NamedTensor::F32(y)) => (x.data().iter().map(|&v| v as f64).collect(), y.data().iter().map(|&v| v as f64).collect()),
                    (NamedTensor::F64(x, _), NamedTensor::F64(y, _)) => (x.clone(), y.clone()),
                    _ => die(format!("{name}: kinds differ")),
                };
                let max_abs = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
                let max_rel = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / p.abs().max(1.0)).fold(0.0, f64::max);
                let num: f64 = x.iter().zip(&y).map(|(p, q)| (p - q) * (p - q)).sum::<f64>().sqrt();
                let den: f64 = x.iter().map(|p| p * p).sum::<f64>().sqrt();
                let rel_l2 = if den > 0.0 { num / den } else { num };
                println!("{name:<16} {max_abs:>12.3e} {max_rel:>12.3e} {rel_l2:>12.3e}");
                json!({"max_abs": max_abs, "max_rel": max_rel, "rel_l2": rel_l2})
            }
        };
        report.insert(name.clone(), entry);
    }
    if let Some(p) = json_out {
        let doc = json!({"model": model_path, "golden": golden_path, "cpu": bf16::cpu_summary(), "bf16_kernel": bf16::kernel().map(|k| k.name()), "load_s": {"fp32": load32, "bf16": load16}, "outputs": report});
        std::fs::write(&p, serde_json::to_string_pretty(&doc).unwrap_or_default()).unwrap_or_else(|e| die(e));
    }
}
