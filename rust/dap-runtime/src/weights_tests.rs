//! Broken and valid weights files written to a temp dir; each error must name its cause.

use std::sync::atomic::{AtomicUsize, Ordering};

use super::*;

/// A temp file removed on drop.
struct TempFile(PathBuf);

impl TempFile {
    fn new(tag: &str, bytes: &[u8]) -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("dap-weights-{}-{n}-{tag}.safetensors", std::process::id()));
        std::fs::write(&p, bytes).expect("write temp file");
        TempFile(p)
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Serialises a safetensors file by hand so tests can also produce broken ones.
fn st_bytes(meta: Option<&[(&str, &str)]>, tensors: &[(&str, &str, &[usize], Vec<u8>)]) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    if let Some(m) = meta {
        let obj: serde_json::Map<String, serde_json::Value> = m.iter().map(|(k, v)| (k.to_string(), (*v).into())).collect();
        header.insert("__metadata__".into(), obj.into());
    }
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in tensors {
        let start = data.len();
        data.extend_from_slice(bytes);
        header.insert(
            name.to_string(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut text = serde_json::Value::Object(header).to_string().into_bytes();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text);
    out.extend(data);
    out
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

const GOOD_META: &[(&str, &str)] = &[("format", "dap-pose"), ("version", "1"), ("config", r#"{"name": "tiny", "dim": 4}"#)];

fn good_file() -> Vec<u8> {
    st_bytes(
        Some(GOOD_META),
        &[
            ("enc.weight", "F32", &[2, 3], f32s(&[1., 2., 3., 4., 5., 6.])),
            ("enc.bias", "F32", &[2], f32s(&[0.5, -0.5])),
            ("bn.num_batches_tracked", "I64", &[], 7i64.to_le_bytes().to_vec()),
        ],
    )
}

#[test]
fn fixture_dtypes() {
    let b = st_bytes(
        None,
        &[
            ("m_bool", "BOOL", &[3], vec![1, 0, 1]),
            ("m_u8", "U8", &[2], vec![0, 5]),
            ("poses", "F64", &[2], [1.5f64, -2.0].iter().flat_map(|x| x.to_le_bytes()).collect()),
        ],
    );
    let w = Weights::from_bytes_any(b).unwrap();
    assert_eq!(w.get_bool("m_bool").unwrap(), (vec![true, false, true], vec![3]));
    assert_eq!(w.get_bool("m_u8").unwrap(), (vec![false, true], vec![2]));
    assert_eq!(w.get_f64("poses").unwrap(), (vec![1.5, -2.0], vec![2]));
    let msg = w.get_bool("poses").unwrap_err().to_string();
    assert!(msg.contains("wrong dtype: poses is F64, expected BOOL"), "{msg}");
    assert!(w.get_f64("m_u8").is_err());
}

fn open_err(tag: &str, bytes: &[u8]) -> String {
    let f = TempFile::new(tag, bytes);
    match Weights::open(&f.0) {
        Ok(_) => panic!("{tag}: opened a broken file"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn good_file_opens_and_reads() {
    let f = TempFile::new("good", &good_file());
    let w = Weights::open(&f.0).unwrap();
    assert_eq!(w.version(), Some("1"));
    assert_eq!(w.config().unwrap()["dim"], 4);
    let t = w.get("enc.weight", &[2, 3]).unwrap();
    assert_eq!(t.data(), &[1., 2., 3., 4., 5., 6.]);
    assert_eq!(w.get_i64("bn.num_batches_tracked").unwrap(), (vec![7], vec![]));
    assert_eq!(w.names(), vec!["bn.num_batches_tracked", "enc.bias", "enc.weight"]);

    let r = w.report();
    let s = r.pp("enc");
    assert_eq!(s.get("weight", &[2, 3]).data()[5], 6.0);
    assert!(s.get_opt("missing_bias", &[2]).is_none());
    assert_eq!(s.get_opt("bias", &[2]).unwrap().data(), &[0.5, -0.5]);
    r.pp("bn").skip("num_batches_tracked");
    r.finish().unwrap();

    // The in-memory constructor gives the same.
    assert!(Weights::from_bytes(good_file()).is_ok());
}

#[test]
fn missing_file() {
    let p = std::env::temp_dir().join("dap-weights-does-not-exist.safetensors");
    let e = Weights::open(&p).unwrap_err();
    assert!(matches!(e, WeightError::Io { .. }));
    let msg = e.to_string();
    assert!(msg.contains("cannot read weights file") && msg.contains("dap-weights-does-not-exist"), "{msg}");
}

#[test]
fn shorter_than_header_length() {
    let msg = open_err("short", &[1, 2, 3]);
    assert!(msg.contains("truncated") && msg.contains("3 bytes"), "{msg}");
}

#[test]
fn header_length_beyond_file() {
    let mut b = good_file();
    b[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let msg = open_err("hdrlen", &b);
    assert!(msg.contains("header length 1099511627776 runs past the end"), "{msg}");
}

#[test]
fn invalid_json_header() {
    let text = b"{\"a\": [1, 2,, }  ";
    let mut b = (text.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(text);
    let msg = open_err("json", &b);
    assert!(msg.contains("invalid safetensors JSON header") && msg.contains("line 1"), "{msg}");

    // Valid JSON, wrong schema.
    let text = br#"{"t": {"dtype": "F32"}}"#;
    let mut b = (text.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(text);
    let msg = open_err("schema", &b);
    assert!(msg.contains("not a safetensors header"), "{msg}");
}

#[test]
fn truncated_data() {
    let mut b = good_file();
    b.truncate(b.len() - 4);
    let msg = open_err("data", &b);
    assert!(msg.contains("tensor data does not match the header") && msg.contains("truncated"), "{msg}");
}

#[test]
fn metadata_checks() {
    let t = [("x", "F32", &[1usize][..], f32s(&[1.0]))];
    type Meta<'a> = Option<&'a [(&'a str, &'a str)]>;
    let cases: Vec<(Meta, &str)> = vec![
        (None, "no __metadata__"),
        (Some(&[("version", "1"), ("config", "{}")]), "lacks \"format\""),
        (Some(&[("format", "onnx"), ("version", "1"), ("config", "{}")]), "format is \"onnx\", expected \"dap-pose\""),
        (Some(&[("format", "dap-pose"), ("config", "{}")]), "lacks \"version\""),
        (Some(&[("format", "dap-pose"), ("version", "2.0"), ("config", "{}")]), "unsupported format version \"2.0\""),
        (Some(&[("format", "dap-pose"), ("version", "1")]), "lacks \"config\""),
        (Some(&[("format", "dap-pose"), ("version", "1"), ("config", "{nope")]), "config is not valid JSON"),
    ];
    for (i, (meta, want)) in cases.into_iter().enumerate() {
        let msg = open_err(&format!("meta{i}"), &st_bytes(meta, &t));
        assert!(msg.contains(want), "case {i}: {msg}");
    }
    // "1.3" is a supported minor version; open_any skips the checks altogether.
    let ok = st_bytes(Some(&[("format", "dap-pose"), ("version", "1.3"), ("config", "{}")]), &t);
    assert!(Weights::from_bytes(ok).is_ok());
    assert!(Weights::from_bytes_any(st_bytes(None, &t)).is_ok());
}

#[test]
fn report_collects_every_problem_by_name() {
    let b = st_bytes(
        Some(GOOD_META),
        &[
            ("a.weight", "F32", &[2, 2], f32s(&[0.0; 4])),
            ("a.bias", "F16", &[2], vec![0; 4]),
            ("b.weight", "F32", &[3], f32s(&[1.0; 3])),
            ("stale.weight", "F32", &[1], f32s(&[1.0])),
        ],
    );
    let w = Weights::from_bytes(b).unwrap();
    let r = w.report();
    let a = r.pp("a");
    assert_eq!(a.get("weight", &[2, 3]).shape(), &[2, 3], "a wrong shape still yields the expected shape");
    assert_eq!(a.get("bias", &[2]).data(), &[0.0, 0.0]);
    r.pp("b").get("weight", &[3]);
    r.pp("c").get("weight", &[5]);
    let err = r.finish().unwrap_err();
    let WeightError::Problems { problems, .. } = &err else { panic!("{err}") };
    assert_eq!(
        problems,
        &vec![
            WeightProblem::WrongShape { name: "a.weight".into(), expected: vec![2, 3], found: vec![2, 2] },
            WeightProblem::WrongDtype { name: "a.bias".into(), expected: "F32".into(), found: "F16".into() },
            WeightProblem::Missing { name: "c.weight".into(), expected: vec![5] },
            WeightProblem::Unexpected { name: "stale.weight".into(), shape: vec![1] },
        ]
    );
    let msg = err.to_string();
    for want in [
        "4 problems",
        "wrong shape: a.weight is [2, 2], expected [2, 3]",
        "wrong dtype: a.bias is F16, expected F32",
        "missing: c.weight (expected shape [5])",
        "unexpected (not used by the model): stale.weight [1]",
    ] {
        assert!(msg.contains(want), "missing {want:?} in:\n{msg}");
    }
}

#[test]
fn single_get_errors_name_the_tensor() {
    let w = Weights::from_bytes(good_file()).unwrap();
    let msg = w.get("enc.weight", &[3, 2]).unwrap_err().to_string();
    assert!(msg.contains("wrong shape: enc.weight is [2, 3], expected [3, 2]"), "{msg}");
    let msg = w.get("bn.num_batches_tracked", &[]).unwrap_err().to_string();
    assert!(msg.contains("wrong dtype: bn.num_batches_tracked is I64, expected F32"), "{msg}");
    assert!(w.get_i64("enc.bias").is_err());
    assert!(w.get("nope", &[1]).unwrap_err().to_string().contains("missing: nope"));
}

#[test]
fn report_under_prefix_ignores_other_tensors() {
    let w = Weights::from_bytes(good_file()).unwrap();
    let r = WeightsReport::under(&w, "enc.");
    r.pp("enc").get("weight", &[2, 3]);
    let msg = r.finish().unwrap_err().to_string();
    assert!(msg.contains("unexpected (not used by the model): enc.bias") && !msg.contains("bn."), "{msg}");
}
