//! Shared helpers of the input_* tests (fixtures under tests/fixtures/streams, written by
//! tests/fixtures/streams/make_fixtures.py).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/streams")
}

pub fn fixture(name: &str) -> PathBuf {
    fixtures().join(name)
}

/// A fresh scratch directory for one test (removed by the test when it passes).
pub fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dap_input_{}_{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// The hash-generated source images of make_fixtures.py (`source_pixels`).
pub fn source_pixels(h: usize, w: usize, c: usize, seed: u32) -> Vec<u8> {
    (0..h * w * c)
        .map(|i| {
            let mut x = (i as u32).wrapping_mul(0x9E37_79B1) ^ seed.wrapping_mul(0x85EB_CA77);
            x ^= x >> 16;
            x = x.wrapping_mul(0x7FEB_352D);
            x ^= x >> 15;
            x = x.wrapping_mul(0x846C_A68B);
            x ^= x >> 16;
            (x >> 24) as u8
        })
        .collect()
}

pub fn fnv1a64(data: &[u8]) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for &b in data {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100_0000_01B3);
    }
    h
}

/// (max abs diff, share of exactly equal bytes).
pub fn compare(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len(), "lengths differ");
    let max = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
    let eq = a.iter().zip(b).filter(|(x, y)| x == y).count();
    (max, eq as f64 / a.len().max(1) as f64)
}

/// Peak resident memory of this test process (VmHWM), in bytes.
pub fn peak_rss() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}
