//! Broken weights files: `DapPose::load` must answer each with a clear error naming the
//! problem (and every offending tensor), never a panic. The files are built from the bytes
//! of the committed fixture tests/fixtures/model_tiny_vig.safetensors in a temp dir.

mod input_common;

use std::path::PathBuf;

use dap_runtime::{DapPose, Error, WeightError, WeightProblem};
use input_common::peak_rss;
use serde_json::{json, Map, Value};

fn fixture_bytes() -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/model_tiny_vig.safetensors");
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e} (run `python -m dap.export --write-test-fixtures`)", path.display()))
}

/// A safetensors file taken apart: header metadata and (name, dtype, shape, bytes) entries.
struct File {
    metadata: Map<String, Value>,
    tensors: Vec<(String, String, Vec<usize>, Vec<u8>)>,
}

impl File {
    fn parse(bytes: &[u8]) -> Self {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: Map<String, Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let data = &bytes[8 + n..];
        let mut metadata = Map::new();
        let mut tensors = Vec::new();
        for (name, v) in header {
            if name == "__metadata__" {
                metadata = v.as_object().unwrap().clone();
                continue;
            }
            let off: Vec<usize> = v["data_offsets"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
            let shape = v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
            tensors.push((name, v["dtype"].as_str().unwrap().to_string(), shape, data[off[0]..off[1]].to_vec()));
        }
        File { metadata, tensors }
    }

    fn fixture() -> Self {
        Self::parse(&fixture_bytes())
    }

    fn bytes(&self) -> Vec<u8> {
        let mut header = Map::new();
        if !self.metadata.is_empty() {
            header.insert("__metadata__".into(), Value::Object(self.metadata.clone()));
        }
        let mut data = Vec::new();
        for (name, dtype, shape, bytes) in &self.tensors {
            let start = data.len();
            data.extend_from_slice(bytes);
            header.insert(name.clone(), json!({"dtype": dtype, "shape": shape, "data_offsets": [start, data.len()]}));
        }
        let mut h = serde_json::to_vec(&Value::Object(header)).unwrap();
        while !h.len().is_multiple_of(8) {
            h.push(b' ');
        }
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&h);
        out.extend_from_slice(&data);
        out
    }

    fn tensor(&mut self, name: &str) -> &mut (String, String, Vec<usize>, Vec<u8>) {
        self.tensors.iter_mut().find(|t| t.0 == name).unwrap_or_else(|| panic!("fixture lacks {name}"))
    }

    fn remove(&mut self, name: &str) {
        let before = self.tensors.len();
        self.tensors.retain(|t| t.0 != name);
        assert_eq!(self.tensors.len() + 1, before, "fixture lacks {name}");
    }

    fn config(&self) -> Value {
        serde_json::from_str(self.metadata["config"].as_str().unwrap()).unwrap()
    }

    fn set_config(&mut self, cfg: &Value) {
        self.metadata.insert("config".into(), Value::String(cfg.to_string()));
    }
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(case: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("dap-bad-weights-{}-{case}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
    fn write(&self, bytes: &[u8]) -> PathBuf {
        let p = self.0.join("model.safetensors");
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Loads `bytes` from a file; the error (which must exist) as text and as the value.
fn load_err(case: &str, bytes: &[u8]) -> (String, Error) {
    let dir = TempDir::new(case);
    let path = dir.write(bytes);
    match DapPose::load(&path) {
        Ok(_) => panic!("{case}: a broken file loaded"),
        Err(e) => {
            let msg = e.to_string();
            println!("{case}: {msg}");
            (msg, e)
        }
    }
}

fn problems(e: &Error) -> Vec<WeightProblem> {
    match e {
        Error::Weights(WeightError::Problems { problems, .. }) => problems.clone(),
        other => panic!("expected a per-tensor problem list, got {other}"),
    }
}

fn assert_contains(msg: &str, needles: &[&str]) {
    for n in needles {
        assert!(msg.contains(n), "error {msg:?} lacks {n:?}");
    }
}

#[test]
fn the_fixture_itself_loads() {
    let dir = TempDir::new("roundtrip");
    // Re-serialising the parsed fixture must give a loadable file (the helper is sound).
    DapPose::load(dir.write(&File::fixture().bytes())).unwrap();
}

#[test]
fn missing_file() {
    let e = DapPose::load("/nonexistent/dir/model.safetensors").unwrap_err();
    assert!(matches!(e, Error::Weights(WeightError::Io { .. })));
    assert_contains(&e.to_string(), &["cannot read weights file", "/nonexistent/dir/model.safetensors"]);
}

#[test]
fn truncated_files() {
    let bytes = fixture_bytes();
    let (msg, e) = load_err("trunc-header", &bytes[..5]);
    assert!(matches!(e, Error::Weights(WeightError::Truncated { len: 5, .. })), "{msg}");
    assert_contains(&msg, &["truncated", "5 bytes"]);
    let (msg, _) = load_err("empty", &[]);
    assert_contains(&msg, &["truncated", "0 bytes"]);
    // Cut in the middle of the tensor data.
    let (msg, e) = load_err("trunc-data", &bytes[..bytes.len() - 1000]);
    assert!(matches!(e, Error::Weights(WeightError::InvalidData { .. })), "{msg}");
    assert_contains(&msg, &["tensor data does not match the header"]);
    // Cut inside the JSON header.
    let (msg, e) = load_err("trunc-json", &bytes[..200]);
    assert!(matches!(e, Error::Weights(WeightError::HeaderLength { .. })), "{msg}");
}

#[test]
fn header_length_beyond_the_file() {
    let mut bytes = fixture_bytes();
    bytes[..8].copy_from_slice(&(10_000_000u64).to_le_bytes());
    let (msg, e) = load_err("header-len", &bytes);
    assert!(matches!(e, Error::Weights(WeightError::HeaderLength { header_len: 10_000_000, .. })), "{msg}");
    assert_contains(&msg, &["header length 10000000 runs past the end of the file"]);
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    load_err("header-len-max", &bytes);
}

#[test]
fn garbage_header() {
    let mut bytes = fixture_bytes();
    bytes[8] = b'[';
    let (msg, e) = load_err("garbage", &bytes);
    assert!(matches!(e, Error::Weights(WeightError::InvalidHeader { .. })), "{msg}");
}

#[test]
fn non_f32_dtype() {
    let mut f = File::fixture();
    // Same byte size (so the header stays consistent), another dtype.
    f.tensor("bcf.proj_v.weight").1 = "I32".into();
    // Half the bytes, F16.
    let t = f.tensor("decoder.head.bias");
    t.1 = "F16".into();
    t.3.truncate(t.3.len() / 2);
    let (msg, e) = load_err("dtype", &f.bytes());
    let p = problems(&e);
    assert_eq!(p.len(), 2, "{msg}");
    assert_contains(&msg, &["wrong dtype: bcf.proj_v.weight is I32, expected F32", "wrong dtype: decoder.head.bias is F16, expected F32"]);
}

#[test]
fn missing_tensor() {
    let mut f = File::fixture();
    f.remove("bcf.proj_v.bias");
    f.remove("visual.conv3_1.bn.running_var");
    let (msg, e) = load_err("missing", &f.bytes());
    assert_eq!(problems(&e).len(), 2, "{msg}");
    assert_contains(&msg, &["missing: bcf.proj_v.bias (expected shape [8])", "missing: visual.conv3_1.bn.running_var (expected shape [8])"]);
}

#[test]
fn wrong_shape() {
    let mut f = File::fixture();
    f.tensor("decoder.head.weight").2 = vec![6, 4, 2]; // same element count as [6, 8, 1]
    let (msg, e) = load_err("shape", &f.bytes());
    assert_eq!(problems(&e).len(), 1, "{msg}");
    assert_contains(&msg, &["wrong shape: decoder.head.weight is [6, 4, 2], expected [6, 8, 1]"]);
}

#[test]
fn unexpected_tensor() {
    let mut f = File::fixture();
    f.tensors.push(("bcf.extra.weight".into(), "F32".into(), vec![4], vec![0; 16]));
    let (msg, e) = load_err("extra", &f.bytes());
    assert_eq!(problems(&e).len(), 1, "{msg}");
    assert_contains(&msg, &["unexpected (not used by the model): bcf.extra.weight [4]"]);
}

#[test]
fn num_batches_tracked_is_tolerated() {
    let mut f = File::fixture();
    f.tensors.push(("visual.conv1.bn.num_batches_tracked".into(), "I64".into(), vec![], 7i64.to_le_bytes().to_vec()));
    let dir = TempDir::new("nbt");
    DapPose::load(dir.write(&f.bytes())).unwrap();
}

#[test]
fn config_of_another_width() {
    // Metadata says the visual features are 32 wide, the tensors are 16 wide: every tensor
    // that depends on that width is named.
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["visual"]["feature_dim"] = json!(32);
    f.set_config(&cfg);
    let (msg, e) = load_err("cfg-width", &f.bytes());
    let names: Vec<String> = problems(&e).iter().map(|p| p.name().to_string()).collect();
    for want in ["visual.fc.weight", "visual.fc.bias", "dta_v.target_proj.weight", "bcf.proj_v.weight"] {
        assert!(names.iter().any(|n| n == want), "{want} not named in {msg}");
    }
    assert_contains(&msg, &["wrong shape: visual.fc.weight is [16, 8], expected [32, 8]"]);
}

#[test]
fn config_of_another_image_size_and_channels() {
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["image_width"] = json!(72); // conv6 map 1x2 instead of 1x1
    cfg["inertial"]["channels"] = json!([8, 8, 16]);
    f.set_config(&cfg);
    let (msg, _) = load_err("cfg-size", &f.bytes());
    assert_contains(&msg, &["visual.fc.weight", "inertial.block3.conv.weight", "inertial.block3.bn.weight", "inertial.fc.weight"]);
}

#[test]
fn config_of_another_variant() {
    // VI in the metadata, VIG tensors in the file: the GNSS branch is unexpected.
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["modalities"] = json!("VI");
    // (a VI config has no GNSS speed for the translation prior)
    cfg["prior"]["translation"] = json!("none");
    f.set_config(&cfg);
    let (msg, e) = load_err("cfg-vi", &f.bytes());
    let p = problems(&e);
    assert!(p.iter().any(|p| matches!(p, WeightProblem::Unexpected { name, .. } if name == "gnss.input_proj.weight")), "{msg}");
    assert!(p.iter().any(|p| matches!(p, WeightProblem::Unexpected { name, .. } if name.starts_with("dta_g."))), "{msg}");
    // bcf.proj_g reads visual features in VI.
    assert_contains(&msg, &["wrong shape: bcf.proj_g.weight is [8, 8], expected [8, 16]"]);

    // use_dta off in the metadata, DTA tensors in the file.
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["use_dta"] = json!(false);
    f.set_config(&cfg);
    let (msg, _) = load_err("cfg-nodta", &f.bytes());
    assert_contains(&msg, &["unexpected (not used by the model): dta_v.ref_proj.weight"]);
}

#[test]
fn invalid_config_in_metadata() {
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["bcf"]["heads"] = json!(3);
    f.set_config(&cfg);
    let (msg, e) = load_err("cfg-invalid", &f.bytes());
    assert!(matches!(e, Error::Config(_)), "{msg}");
    assert_contains(&msg, &["__metadata__ config", "bcf.d_model=8 must be divisible by bcf.heads=3"]);

    let mut cfg = f.config();
    cfg.as_object_mut().unwrap().remove("decoder");
    f.set_config(&cfg);
    let (msg, _) = load_err("cfg-missing", &f.bytes());
    assert_contains(&msg, &["missing section 'decoder'"]);

    f.metadata.insert("config".into(), json!("{not json"));
    let (msg, e) = load_err("cfg-json", &f.bytes());
    assert!(matches!(e, Error::Weights(WeightError::Metadata { .. })), "{msg}");
    assert_contains(&msg, &["config is not valid JSON"]);
}

#[test]
fn metadata_missing_or_foreign() {
    let mut f = File::fixture();
    f.metadata.insert("format".into(), json!("dap-pose-golden"));
    let (msg, _) = load_err("format", &f.bytes());
    assert_contains(&msg, &["format is \"dap-pose-golden\", expected \"dap-pose\""]);
    f.metadata.insert("format".into(), json!("dap-pose"));
    f.metadata.insert("version".into(), json!("2"));
    let (msg, _) = load_err("version", &f.bytes());
    assert_contains(&msg, &["unsupported format version \"2\""]);
    f.metadata.clear();
    let (msg, _) = load_err("no-metadata", &f.bytes());
    assert_contains(&msg, &["no __metadata__"]);
}

#[test]
fn every_problem_at_once() {
    let mut f = File::fixture();
    f.remove("gnss.input_proj.bias");
    f.tensor("dta_g.ref_proj.weight").2 = vec![16, 8];
    f.tensor("bcf.norm_fuse.weight").1 = "I32".into();
    f.tensors.push(("decoder.conv3.weight".into(), "F32".into(), vec![2], vec![0; 8]));
    let (msg, e) = load_err("all", &f.bytes());
    assert_eq!(problems(&e).len(), 4, "{msg}");
    assert_contains(&msg, &["(4 problems)", "gnss.input_proj.bias", "dta_g.ref_proj.weight", "bcf.norm_fuse.weight", "decoder.conv3.weight"]);
}

// ---------------------------------------------------------------------------------------
// hostile sizes and values (issue 12): errors before anything large is allocated

#[test]
fn absurd_config_sizes_are_config_errors() {
    let cases: [(&str, fn(&mut Value), &str); 5] = [
        ("channels", |c| c["visual"]["channels"][1] = json!(1_000_000), "visual.channels=1000000 is over this runtime's limit"),
        ("image", |c| c["image_width"] = json!(2_000_000), "image_width=2000000 is over this runtime's limit"),
        ("offsets", |c| {
            c["offset_min"] = json!(-1_000_000_000i64);
            c["offset_max"] = json!(1_000_000_000i64);
        }, "offset range -1000000000..1000000000 is outside"),
        ("ff", |c| c["bcf"]["ff_dim"] = json!(10_000_000), "bcf.ff_dim=10000000"),
        ("activation", |c| {
            c["image_height"] = json!(4096);
            c["image_width"] = json!(4096);
            c["visual"]["channels"][0] = json!(64);
        }, "activation per frame pair"),
    ];
    for (case, edit, needle) in cases {
        let mut f = File::fixture();
        let mut cfg = f.config();
        edit(&mut cfg);
        f.set_config(&cfg);
        let (msg, e) = load_err(&format!("bounds-{case}"), &f.bytes());
        assert!(matches!(e, Error::Config(_)), "{case}: {msg}");
        assert_contains(&msg, &[needle]);
    }
}

#[test]
fn config_far_larger_than_the_tensors_stops_before_allocating() {
    // widths within the bounds but 64-1000x the file's: conv2 alone would be 1.7e9 values
    let mut f = File::fixture();
    let mut cfg = f.config();
    cfg["visual"]["channels"] = json!([8192, 8192, 8192, 8192, 8192, 8192, 8192, 8192, 8192]);
    f.set_config(&cfg);
    let (msg, e) = load_err("oversized", &f.bytes());
    let p = problems(&e);
    assert!(
        p.iter().any(|p| matches!(p, WeightProblem::Oversized { name, expected, .. }
            if name == "visual.conv2.conv.weight" && expected == &vec![8192, 8192, 5, 5])),
        "{msg}"
    );
    assert!(!p.iter().any(|p| matches!(p, WeightProblem::Unexpected { .. })), "no unused-tensor noise after the stop: {msg}");
    assert_contains(&msg, &["config does not fit the weights", "visual.conv2.conv.weight"]);
    let rss = peak_rss();
    assert!(rss < 1 << 30, "peak RSS {rss} bytes");
}

#[test]
fn non_finite_and_overflowing_weights_are_load_errors() {
    for (case, value) in [("nan", f32::NAN), ("inf", f32::INFINITY), ("neg-inf", f32::NEG_INFINITY), ("huge", 3e38)] {
        let mut f = File::fixture();
        let t = f.tensor("visual.conv1.conv.weight");
        t.3[8..12].copy_from_slice(&value.to_le_bytes());
        t.3[40..44].copy_from_slice(&value.to_le_bytes());
        let (msg, e) = load_err(&format!("values-{case}"), &f.bytes());
        let p = problems(&e);
        assert!(
            p.iter().any(|p| matches!(p, WeightProblem::BadValues { name, count: 2, first: 2, .. } if name == "visual.conv1.conv.weight")),
            "{case}: {msg}"
        );
        assert_contains(&msg, &["bad values", "visual.conv1.conv.weight", "2 NaN, infinite"]);
    }
    // a large but plausible value still loads
    let mut f = File::fixture();
    f.tensor("visual.conv1.conv.weight").3[8..12].copy_from_slice(&1e6f32.to_le_bytes());
    let dir = TempDir::new("values-ok");
    DapPose::load(dir.write(&f.bytes())).unwrap();
}
