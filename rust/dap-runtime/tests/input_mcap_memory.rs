//! Resident memory of the MCAP reader does not grow with the recording (docs/RELIABILITY.md,
//! "Memory on long streams"): over a 64 MiB recording, the pages of the file mapping that are
//! resident (the mapping's `Rss` in /proc/self/smaps) stay below a bound of a few chunks,
//! whether the file is read through its chunk index, linearly chunk by chunk, or linearly
//! without chunks; and every event still reads back exactly as written.
//!
//! Linux only (smaps). One test in its own binary, so no other test maps files meanwhile.

mod input_common;

use std::collections::BTreeMap;
use std::path::Path;

use dap_runtime::input::{Event, McapSource, TopicOptions};
use input_common::{fnv1a64, scratch};

const BASE: u64 = 1_600_000_000_000_000_000;
/// Compressed-image payload per frame (incompressible bytes; the chunks are uncompressed).
const FRAME_BYTES: usize = 64 << 10;
/// 1024 frames of 64 KiB: a 64 MiB recording of ~64 chunks of 1 MiB.
const FRAMES: usize = 1024;
/// The most of the mapping allowed resident at any time: a chunk or two plus the linear
/// reader's release step (4 MiB) and the kernel's fault-around, far below the file's size.
const RESIDENT_BOUND: u64 = 12 << 20;

struct Cdr(Vec<u8>);

impl Cdr {
    fn new(stamp_ns: u64, frame_id: &str) -> Self {
        let mut c = Cdr(Vec::new());
        c.put(&((stamp_ns / 1_000_000_000) as i32).to_le_bytes());
        c.put(&((stamp_ns % 1_000_000_000) as u32).to_le_bytes());
        c.string(frame_id);
        c
    }
    fn put(&mut self, bytes: &[u8]) {
        while !self.0.len().is_multiple_of(bytes.len().min(8)) {
            self.0.push(0);
        }
        self.0.extend_from_slice(bytes);
    }
    fn string(&mut self, s: &str) {
        self.put(&(s.len() as u32 + 1).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }
    fn finish(self) -> Vec<u8> {
        [vec![0u8, 1, 0, 0], self.0].concat()
    }
}

fn imu_payload(stamp_ns: u64, x: f64) -> Vec<u8> {
    let mut c = Cdr::new(stamp_ns, "imu");
    let mut values = vec![0.0, 0.0, 0.0, 1.0, -1.0];
    values.extend([0.0; 8]);
    values.extend([0.01 * x.cos(), 0.0, 0.05 * x.sin()]);
    values.extend([0.0; 9]);
    values.extend([0.3 * x.sin(), 0.0, 9.81]);
    values.extend([0.0; 9]);
    for v in values {
        c.put(&f64::to_le_bytes(v));
    }
    c.finish()
}

fn image_payload(stamp_ns: u64, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr::new(stamp_ns, "camera");
    c.string("png");
    c.put(&(data.len() as u32).to_le_bytes());
    c.0.extend_from_slice(data);
    c.finish()
}

/// Writes the recording with `opts` (compression off) and returns what each event must
/// read back as: (stamp, digest of its values or image bytes).
fn write_recording(path: &Path, opts: mcap::WriteOptions) -> Vec<(i64, u64)> {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut w = opts.compression(None).create(file).expect("writer");
    let imu_schema = w.add_schema("sensor_msgs/msg/Imu", "ros2msg", b"").expect("schema");
    let cam_schema = w.add_schema("sensor_msgs/msg/CompressedImage", "ros2msg", b"").expect("schema");
    let imu = w.add_channel(imu_schema, "/imu/data", "cdr", &BTreeMap::new()).expect("channel");
    let cam = w.add_channel(cam_schema, "/camera/image_raw/compressed", "cdr", &BTreeMap::new()).expect("channel");
    let mut expected = Vec::new();
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut seq = 0u32;
    let mut write = |w: &mut mcap::Writer<std::io::BufWriter<std::fs::File>>, channel_id: u16, t: u64, data: &[u8]| {
        let header = mcap::records::MessageHeader { channel_id, sequence: seq, log_time: t, publish_time: t };
        w.write_to_known_channel(&header, data).expect("write");
        seq += 1;
    };
    for k in 0..FRAMES as u64 {
        let t = BASE + k * 100_000_000;
        for n in (if k == 0 { 0 } else { 10 * k - 9 })..=10 * k {
            let ts = BASE + n * 10_000_000;
            let x = n as f64 * 0.01;
            write(&mut w, imu, ts, &imu_payload(ts, x));
            expected.push((ts as i64, imu_digest([0.3 * x.sin(), 0.0, 9.81], [0.01 * x.cos(), 0.0, 0.05 * x.sin()])));
        }
        let data: Vec<u8> = (0..FRAME_BYTES)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                (seed >> 56) as u8
            })
            .collect();
        write(&mut w, cam, t, &image_payload(t, &data));
        expected.push((t as i64, fnv1a64(&data)));
    }
    w.finish().expect("finish");
    expected
}

fn imu_digest(accel: [f64; 3], gyro: [f64; 3]) -> u64 {
    let bytes: Vec<u8> = accel.iter().chain(&gyro).flat_map(|v| v.to_le_bytes()).collect();
    fnv1a64(&bytes)
}

/// Resident bytes of this process's mappings of `path` (the `Rss:` of its smaps entries).
fn resident_bytes_of(path: &Path) -> u64 {
    let path = path.to_str().expect("utf-8 path");
    let smaps = std::fs::read_to_string("/proc/self/smaps").expect("/proc/self/smaps");
    let mut inside = false;
    let mut kib = 0u64;
    for line in smaps.lines() {
        let first = line.split_whitespace().next().unwrap_or("");
        if first.contains('-') && !first.ends_with(':') {
            // a mapping's header line: "start-end perms offset dev inode [path]"
            inside = line.ends_with(path);
        } else if inside {
            if let Some(v) = line.strip_prefix("Rss:") {
                kib += v.trim().trim_end_matches("kB").trim().parse::<u64>().expect("Rss value");
            }
        }
    }
    kib * 1024
}

/// Reads every event of `path`, checking each against `expected`; returns the peak resident
/// bytes of the file's mapping, sampled every 16 events.
fn read_back(path: &Path, expected: &[(i64, u64)]) -> u64 {
    let src = McapSource::open(path, &TopicOptions::default()).expect("open");
    let mut peak = resident_bytes_of(path);
    let mut n = 0;
    for (i, ev) in src.events().enumerate() {
        let ev = ev.expect("event");
        let got = match &ev {
            Event::Imu { stamp_ns, accel, gyro } => (*stamp_ns, imu_digest(*accel, *gyro)),
            Event::Image { stamp_ns, data, .. } => (*stamp_ns, fnv1a64(data)),
            other => panic!("unexpected event {other:?}"),
        };
        assert_eq!(Some(&got), expected.get(i), "event {i} of {}", path.display());
        if i % 16 == 0 {
            peak = peak.max(resident_bytes_of(path));
        }
        n += 1;
    }
    assert_eq!(n, expected.len(), "event count of {}", path.display());
    peak.max(resident_bytes_of(path))
}

#[test]
#[cfg(target_os = "linux")]
fn resident_file_pages_stay_bounded_on_a_long_recording() {
    let dir = scratch("memory");
    let dir = dir.canonicalize().expect("canonical scratch dir"); // smaps names the real path
    let cases = [
        ("indexed", mcap::WriteOptions::new()),
        ("chunked, no chunk index", mcap::WriteOptions::new().emit_chunk_indexes(false)),
        ("unchunked", mcap::WriteOptions::new().use_chunks(false)),
    ];
    for (i, (what, opts)) in cases.into_iter().enumerate() {
        let path = dir.join(format!("long_{i}.mcap"));
        let expected = write_recording(&path, opts);
        let size = std::fs::metadata(&path).expect("size").len();
        assert!(size > 64 << 20, "{what}: the recording is {size} bytes");
        let peak = read_back(&path, &expected);
        eprintln!("{what}: {size} byte recording, peak {peak} bytes of it resident");
        assert!(
            peak <= RESIDENT_BOUND,
            "{what}: {peak} bytes of the {size}-byte recording were resident at once (bound {RESIDENT_BOUND}): \
             the reader keeps the pages it has read"
        );
        std::fs::remove_file(&path).expect("remove");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
