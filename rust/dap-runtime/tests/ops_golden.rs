//! Op parity against PyTorch: tests/fixtures/ops_golden.safetensors, written by
//! scripts/make_op_golden.py, holds torch's state_dicts (real weight names), inputs and
//! outputs. Modules are built through `WeightsReport` so every tensor of a case must be used.
//! `cargo test -p dap-runtime --test ops_golden -- --nocapture` prints each case's diff.

use std::path::PathBuf;

use dap_runtime::ops::*;
use dap_runtime::{Result, Scope, Tensor, Weights, WeightsReport};

/// Max abs diff per op: 14x the largest measured, 7.2e-7 (conv3; AMD EPYC Zen 4, AVX-512
/// and DAP_SGEMM=gemm).
const TOL: f32 = 1e-5;
/// Transformer layers and stacks (outputs ~1 after their LayerNorms): 14x the largest
/// measured, 7.2e-7 (encstack with DAP_SGEMM=gemm; 4.8e-7 with AVX-512). Was 1e-4, 140x.
const TOL_TRANSFORMER: f32 = 1e-5;

fn fixture() -> Weights {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/ops_golden.safetensors");
    if !path.exists() {
        panic!(
            "golden fixture {} is missing: run `.venv/bin/python scripts/make_op_golden.py` from the repository root",
            path.display()
        );
    }
    Weights::open_any(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn io(w: &Weights, case: &str, name: &str) -> Tensor {
    w.get_any(&format!("io.{case}.{name}")).unwrap_or_else(|e| panic!("{e}"))
}

fn mask(w: &Weights, case: &str, name: &str) -> Vec<bool> {
    w.get_bool(&format!("io.{case}.{name}")).unwrap_or_else(|e| panic!("{e}")).0
}

/// Builds a module from the tensors under `prefix.` and checks that it used all of them.
fn build<T>(w: &Weights, prefix: &str, f: impl FnOnce(&Scope) -> Result<T>) -> T {
    let report = WeightsReport::under(w, &format!("{prefix}."));
    let m = f(&report.pp(prefix)).unwrap_or_else(|e| panic!("{prefix}: {e}"));
    report.finish().unwrap_or_else(|e| panic!("{e}"));
    m
}

fn check(case: &str, got: &Tensor, want: &Tensor, tol: f32) {
    let d = got.max_abs_diff(want).unwrap_or_else(|e| panic!("{case}: {e}"));
    println!("{case:<18} max abs diff {d:.3e}");
    assert!(d <= tol, "{case}: max abs diff {d} > {tol}");
}

fn leaky() -> Activation {
    Activation::LeakyRelu(LEAKY_SLOPE)
}

#[test]
fn conv2d_bn_folded_leaky() {
    let w = fixture();
    for (case, cin, cout, k) in [("conv7", 6, 8, 7), ("conv5", 8, 12, 5)] {
        let conv = build(&w, case, |s| {
            let bn = BatchNorm::load(&s.pp("1"), cout, NORM_EPS)?;
            Ok(Conv2d::load(&s.pp("0"), cin, cout, k, 2, (k - 1) / 2, false)?.fold_batch_norm(&bn)?.with_activation(leaky()))
        });
        check(case, &conv.forward(&io(&w, case, "input")).unwrap(), &io(&w, case, "output"), TOL);
    }
}

#[test]
fn conv2d_bias_and_1x1() {
    let w = fixture();
    let c3 = build(&w, "conv3", |s| Ok(Conv2d::load(s, 12, 16, 3, 1, 1, true)?.with_activation(leaky())));
    check("conv3", &c3.forward(&io(&w, "conv3", "input")).unwrap(), &io(&w, "conv3", "output"), TOL);
    let c1 = build(&w, "conv1x1", |s| Conv2d::load(s, 4, 5, 1, 1, 0, true));
    check("conv1x1", &c1.forward(&io(&w, "conv1x1", "input")).unwrap(), &io(&w, "conv1x1", "output"), TOL);
}

#[test]
fn conv1d_bn_standalone_and_folded() {
    let w = fixture();
    let (conv, bn) = build(&w, "conv1d_bn", |s| Ok((Conv1d::load(&s.pp("0"), 6, 16, 3, 1, 1, true)?, BatchNorm::load(&s.pp("1"), 16, NORM_EPS)?)));
    let x = io(&w, "conv1d_bn", "input");
    let standalone = bn.forward(&conv.forward(&x).unwrap()).unwrap();
    check("conv1d+bn", &standalone, &io(&w, "conv1d_bn", "bn_output"), TOL);
    let fused = conv.fold_batch_norm(&bn).unwrap().with_activation(leaky());
    check("conv1d+bn folded", &fused.forward(&x).unwrap(), &io(&w, "conv1d_bn", "output"), TOL);
}

#[test]
fn linear_layernorm_softmax() {
    let w = fixture();
    let lin = build(&w, "linear", |s| Linear::load(s, 24, 10, true));
    check("linear", &lin.forward(&io(&w, "linear", "input")).unwrap(), &io(&w, "linear", "output"), TOL);
    let ln = build(&w, "layernorm", |s| Ok(LayerNorm::load(s, 16, NORM_EPS)));
    check("layernorm", &ln.forward(&io(&w, "layernorm", "input")).unwrap(), &io(&w, "layernorm", "output"), TOL);
    check("softmax", &softmax_last(&io(&w, "softmax", "input")), &io(&w, "softmax", "output"), TOL);
}

#[test]
fn multihead_attention() {
    let w = fixture();
    let mha = build(&w, "mha", |s| MultiheadAttention::load(s, 16, 4));
    let x = io(&w, "mha_self_causal", "input");
    check("mha self causal", &mha.self_attention(&x, AttnMask::causal(), None).unwrap(), &io(&w, "mha_self_causal", "output"), TOL);

    let (q, mem) = (io(&w, "mha_cross", "query"), io(&w, "mha_cross", "memory"));
    let kpm = mask(&w, "mha_cross", "key_padding_mask");
    let want = io(&w, "mha_cross", "output");
    check("mha cross kpm", &mha.cross_attention(&q, &mem, AttnMask::None, Some(&kpm)).unwrap(), &want, TOL);
    check("mha q,k,v kpm", &mha.forward(&q, &mem, &mem, AttnMask::None, Some(&kpm)).unwrap(), &want, TOL);

    let fmask = io(&w, "mha_additive", "attn_mask");
    check("mha additive", &mha.cross_attention(&q, &mem, AttnMask::Additive(&fmask), None).unwrap(), &io(&w, "mha_additive", "output"), TOL);
    check("mha causal+4", &mha.cross_attention(&q, &mem, AttnMask::Causal(4), None).unwrap(), &io(&w, "mha_offset", "output"), TOL);
}

#[test]
fn transformer_encoder() {
    let w = fixture();
    let x = io(&w, "enc", "input");
    for (case, norm_first) in [("enc", false), ("enc_nf", true)] {
        let dims = TransformerDims { norm_first, ..TransformerDims::new(16, 4, 32) };
        let layer = build(&w, case, |s| TransformerEncoderLayer::load(s, &dims));
        check(case, &layer.forward(&x, AttnMask::causal(), None).unwrap(), &io(&w, case, "output"), TOL_TRANSFORMER);
    }
    let stack = build(&w, "encstack", |s| TransformerEncoder::load(s, &TransformerDims::new(16, 4, 32), 2, true));
    check("encstack", &stack.forward(&x, AttnMask::causal(), None).unwrap(), &io(&w, "encstack", "output"), TOL_TRANSFORMER);
}

#[test]
fn transformer_decoder() {
    let w = fixture();
    let dims = TransformerDims::new(16, 4, 32);
    let dec1 = build(&w, "dec1", |s| TransformerDecoderLayer::load(s, &dims));
    let got = dec1.forward(&io(&w, "dec1", "tgt"), &io(&w, "dec1", "memory"), DecoderMasks::default()).unwrap();
    check("dec1", &got, &io(&w, "dec1", "output"), TOL_TRANSFORMER);

    let dc = build(&w, "dec_causal", |s| TransformerDecoderLayer::load(s, &dims));
    let masks = DecoderMasks { tgt: AttnMask::causal(), memory: AttnMask::causal(), ..Default::default() };
    let got = dc.forward(&io(&w, "dec_causal", "tgt"), &io(&w, "dec_causal", "memory"), masks).unwrap();
    check("dec_causal", &got, &io(&w, "dec_causal", "output"), TOL_TRANSFORMER);

    let stack = build(&w, "decstack", |s| TransformerDecoder::load(s, &dims, 2, true));
    let kpm = mask(&w, "decstack", "memory_key_padding_mask");
    let masks = DecoderMasks { memory_key_padding: Some(&kpm), ..Default::default() };
    let got = stack.forward(&io(&w, "decstack", "tgt"), &io(&w, "decstack", "memory"), masks).unwrap();
    check("decstack", &got, &io(&w, "decstack", "output"), TOL_TRANSFORMER);
}

#[test]
fn position_encoding() {
    let w = fixture();
    check("posenc", &sinusoidal_table(60, 16), &io(&w, "posenc", "output"), TOL);
}

#[test]
fn cosine_similarity_matches_torch() {
    let w = fixture();
    let (a, b) = (io(&w, "cosine", "target"), io(&w, "cosine", "refs"));
    let mut got = Vec::new();
    for i in 0..a.shape()[0] {
        got.extend(cosine_similarity_rows(a.row(i).unwrap(), &b.get0(i).unwrap()).unwrap());
    }
    check("cosine", &Tensor::new(got, &[3, 7]).unwrap(), &io(&w, "cosine", "output"), TOL);
}

#[test]
fn argmax_matches_torch() {
    let w = fixture();
    let got = argmax_last(&io(&w, "argmax", "input")).unwrap();
    let (want, _) = w.get_i64("io.argmax.output").unwrap();
    let want: Vec<usize> = want.into_iter().map(|v| v as usize).collect();
    println!("argmax             {got:?} (torch {want:?})");
    assert_eq!(got, want);
}
