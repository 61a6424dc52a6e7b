//! GNSS status and stated accuracy: NavSatFix status and position_covariance read from MCAP
//! (diagonal, full, UNKNOWN), the 3- and 6-column gnss files of a KITTI folder, and the stream
//! engine carrying the covariance next to the fix and dropping hostile ones with a warning.

mod input_common;

use std::collections::BTreeMap;
use std::path::Path;

use dap_runtime::input::{
    Event, EventKind, GnssCovariance, KittiOptions, KittiSource, McapSource, TopicOptions, COVARIANCE_TYPE_DIAGONAL_KNOWN,
    COVARIANCE_TYPE_KNOWN, GNSS_STATUS_FIX, GNSS_STATUS_NO_FIX,
};
use dap_runtime::stream::{Engine, EngineOptions, WarningKind};
use dap_runtime::DapPose;
use input_common::{fixture, scratch};

// ---------------------------------------------------------------------------------------
// a NavSatFix in little-endian CDR (the layout cdr.rs decodes)

struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(Vec::new())
    }
    fn align(&mut self, n: usize) {
        while !self.0.len().is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn put(&mut self, bytes: &[u8]) {
        self.align(bytes.len().min(8));
        self.0.extend_from_slice(bytes);
    }
    fn finish(self) -> Vec<u8> {
        let mut out = vec![0u8, 1, 0, 0];
        out.extend(self.0);
        out
    }
}

fn nav_sat_fix(stamp_ns: u64, status: i8, lla: [f64; 3], covariance: [f64; 9], covariance_type: u8) -> Vec<u8> {
    let mut c = Cdr::new();
    c.put(&((stamp_ns / 1_000_000_000) as i32).to_le_bytes());
    c.put(&((stamp_ns % 1_000_000_000) as u32).to_le_bytes());
    c.put(&5u32.to_le_bytes());
    c.0.extend_from_slice(b"gnss\0");
    c.0.push(status as u8);
    c.put(&1u16.to_le_bytes());
    for v in lla.iter().chain(covariance.iter()) {
        c.put(&v.to_le_bytes());
    }
    c.0.push(covariance_type);
    c.finish()
}

/// The fixture recording's camera and IMU messages with `fixes` (log time, payload) as its
/// /gnss/fix topic.
fn recording_with_fixes(path: &Path, fixes: &[(u64, Vec<u8>)]) {
    let bytes = std::fs::read(fixture("seq00_png_zstd.mcap")).expect("fixture");
    let mut messages: Vec<(String, String, u64, Vec<u8>)> = mcap::MessageStream::new(&bytes)
        .expect("stream")
        .map(|m| m.expect("message"))
        .filter(|m| m.channel.topic != "/gnss/fix")
        .map(|m| {
            let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            (m.channel.topic.clone(), schema, m.log_time, m.data.into_owned())
        })
        .collect();
    messages.extend(fixes.iter().map(|(t, d)| ("/gnss/fix".to_string(), "sensor_msgs/msg/NavSatFix".to_string(), *t, d.clone())));
    messages.sort_by_key(|m| m.2);
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut w = mcap::WriteOptions::new().create(file).expect("writer");
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    for (seq, (topic, schema, log_time, data)) in messages.iter().enumerate() {
        let id = match channels.get(topic) {
            Some(&id) => id,
            None => {
                let sid = w.add_schema(schema, "ros2msg", b"").expect("schema");
                let id = w.add_channel(sid, topic, "cdr", &BTreeMap::new()).expect("channel");
                channels.insert(topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader { channel_id: id, sequence: seq as u32, log_time: *log_time, publish_time: *log_time };
        w.write_to_known_channel(&header, data).expect("write");
    }
    w.finish().expect("finish");
}

fn gnss_events(events: impl Iterator<Item = Result<Event, dap_runtime::input::InputError>>) -> Vec<Event> {
    events.map(|e| e.expect("event")).filter(|e| e.kind() == EventKind::Gnss).collect()
}

const BASE: u64 = 1_600_000_000_000_000_000;
const LLA: [f64; 3] = [49.011, 8.416, 112.5];

#[test]
fn mcap_status_and_covariance() {
    let dir = scratch("gnss_mcap");
    let path = dir.join("fixes.mcap");
    let diag_with_noise = [4.0, 0.7, 0.7, 0.7, 9.0, 0.7, 0.7, 0.7, 16.0];
    let full = [4.0, 1.0, 0.5, 1.0, 9.0, -0.25, 0.5, -0.25, 16.0];
    let fixes = vec![
        (BASE, nav_sat_fix(BASE, 0, LLA, [0.0; 9], 0)),
        // DIAGONAL_KNOWN: only the diagonal counts
        (BASE + 100_000_000, nav_sat_fix(BASE + 100_000_000, 0, LLA, diag_with_noise, 2)),
        (BASE + 200_000_000, nav_sat_fix(BASE + 200_000_000, 0, LLA, full, 3)),
        (BASE + 300_000_000, nav_sat_fix(BASE + 300_000_000, -1, [f64::NAN; 3], [0.0; 9], 0)),
        // UNKNOWN: whatever the numbers say, no stated accuracy
        (BASE + 400_000_000, nav_sat_fix(BASE + 400_000_000, 0, LLA, [1.0; 9], 0)),
        // hostile values are passed on (the engine refuses them), not an input error
        (BASE + 500_000_000, nav_sat_fix(BASE + 500_000_000, 0, LLA, [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], 2)),
        (BASE + 600_000_000, nav_sat_fix(BASE + 600_000_000, 2, LLA, [f64::NAN; 9], 1)),
        // NO_FIX with numbers in it is an outage all the same
        (BASE + 700_000_000, nav_sat_fix(BASE + 700_000_000, -1, LLA, diag_with_noise, 2)),
    ];
    recording_with_fixes(&path, &fixes);
    let src = McapSource::open(&path, &TopicOptions::default()).expect("open");
    let got = gnss_events(src.events());
    assert_eq!(got.len(), 8);
    let fields: Vec<(i8, bool, Option<GnssCovariance>)> = got
        .iter()
        .map(|e| match e {
            Event::Gnss { status, covariance, .. } => (*status, e.is_gnss_outage(), *covariance),
            _ => unreachable!(),
        })
        .collect();
    assert_eq!(fields[0], (GNSS_STATUS_FIX, false, None));
    let diag = GnssCovariance { covariance: [4.0, 0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 0.0, 16.0], covariance_type: COVARIANCE_TYPE_DIAGONAL_KNOWN };
    assert_eq!(fields[1], (GNSS_STATUS_FIX, false, Some(diag)));
    assert_eq!((diag.sigma_h(), diag.sigma_v()), ((6.5f64).sqrt(), 4.0));
    assert_eq!(fields[2], (GNSS_STATUS_FIX, false, Some(GnssCovariance { covariance: full, covariance_type: COVARIANCE_TYPE_KNOWN })));
    assert_eq!((fields[3].0, fields[3].1, fields[3].2), (GNSS_STATUS_NO_FIX, true, None), "NO_FIX is an outage");
    assert_eq!(fields[4], (GNSS_STATUS_FIX, false, None));
    assert!(fields[5].2.is_some_and(|c| c.check().is_err()));
    assert!(fields[6].2.is_some_and(|c| c.check().is_err()));
    assert!(!fields[6].1, "STATUS_GBAS_FIX (2) is a fix");
    assert_eq!(fields[7].0, GNSS_STATUS_NO_FIX);
    assert!(fields[7].1, "NO_FIX with finite coordinates is an outage");
    for c in [diag, GnssCovariance { covariance: full, covariance_type: 3 }, GnssCovariance::diagonal(0.0, 0.0)] {
        assert_eq!(c.check(), Ok(()), "{c:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn hostile_covariances_are_refused() {
    let ok = GnssCovariance::diagonal(1.0, 2.0);
    let with = |i: usize, v: f64, ty: u8| {
        let mut c = ok;
        c.covariance[i] = v;
        c.covariance_type = ty;
        c
    };
    let cases = [
        (with(0, -1.0, 2), "outside"),
        (with(4, f64::NAN, 2), "non-finite"),
        (with(8, f64::INFINITY, 2), "non-finite"),
        (with(8, 1e12, 2), "outside"),
        (with(1, 0.5, 3), "symmetric"),
        (with(5, 7.0, 7), "undefined"),
        (with(0, 0.0, 0), "undefined"),
    ];
    for (c, what) in cases {
        let err = c.check().expect_err(what);
        assert!(err.contains(what), "{what}: {err}");
    }
    // symmetric but not positive semi-definite
    let mut c = GnssCovariance { covariance: [1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0], covariance_type: 3 };
    assert!(c.check().expect_err("psd").contains("positive semi-definite"));
    // every 2x2 minor fine, the determinant negative
    c.covariance = [1.0, 0.9, 0.9, 0.9, 1.0, -0.9, 0.9, -0.9, 1.0];
    assert!(c.check().expect_err("det").contains("determinant"), "{:?}", c.check());
}

// ---------------------------------------------------------------------------------------
// KITTI folder

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir") {
        let e = e.expect("entry");
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).expect("copy");
        }
    }
}

/// The fixture's gnss/00.txt (12 lines, outages at frames 4 and 5) in 6 columns: frame 7 has
/// no report, every fix states sigma (0.5 + 0.1 k, 1 + 0.1 k).
fn six_columns(text: &str) -> String {
    text.lines()
        .enumerate()
        .map(|(k, l)| match k {
            4 | 5 => "nan nan nan 0 nan nan".to_string(),
            7 => "nan nan nan 2 nan nan".to_string(),
            _ => format!("{l} 1 {} {}", 0.5 + 0.1 * k as f64, 1.0 + 0.1 * k as f64),
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

#[test]
fn kitti_folder_reads_3_and_6_column_gnss_files() {
    // old files: no stated accuracy, every frame a fix event
    let old = KittiSource::open(&fixture("kitti"), "00", &KittiOptions::default()).expect("fixture");
    let events = gnss_events(old.events());
    assert_eq!(events.len(), 12);
    assert!(events.iter().all(|e| matches!(e, Event::Gnss { covariance: None, .. })));
    assert!(old.gnss_lines.as_ref().expect("lines").iter().all(|l| l.reported && l.sigma.is_none()));

    let dir = scratch("gnss_kitti");
    copy_dir(&fixture("kitti"), &dir);
    let g = dir.join("gnss/00.txt");
    let original = std::fs::read_to_string(&g).expect("gnss");
    std::fs::write(&g, six_columns(&original)).expect("write");
    let src = KittiSource::open(&dir, "00", &KittiOptions::default()).expect("6 columns");
    let events = gnss_events(src.events());
    assert_eq!(events.len(), 11, "no event for the frame without a report");
    let stamps: Vec<i64> = events.iter().map(Event::stamp_ns).collect();
    assert!(!stamps.contains(&src.frame_stamp_ns(7)) && stamps.contains(&src.frame_stamp_ns(8)));
    for e in &events {
        let Event::Gnss { stamp_ns, status, covariance, lat, .. } = e else { unreachable!() };
        let k = (0..12).find(|&k| src.frame_stamp_ns(k) == *stamp_ns).expect("a frame stamp");
        if k == 4 || k == 5 {
            assert_eq!((*status, *covariance), (GNSS_STATUS_NO_FIX, None));
            assert!(lat.is_nan());
        } else {
            let c = covariance.expect("stated");
            assert_eq!(*status, GNSS_STATUS_FIX);
            assert_eq!(c, GnssCovariance::diagonal(0.5 + 0.1 * k as f64, 1.0 + 0.1 * k as f64));
            assert_eq!(c.check(), Ok(()));
        }
    }
    // max_frames truncates the lines with the fixes
    let short = KittiSource::open(&dir, "00", &KittiOptions { max_frames: Some(6), ..Default::default() }).expect("short");
    assert_eq!(short.gnss_lines.as_ref().map(Vec::len), Some(6));

    // what a 6-column file may not say (each an error naming the line)
    let six = six_columns(&original);
    let lines: Vec<&str> = six.lines().collect();
    let cases = [
        (3, "nan nan nan".to_string(), "expected 6 numbers"),
        (2, format!("{} 3 0.5 1.0", &lines[1].split_whitespace().take(3).collect::<Vec<_>>().join(" ")), "status 3"),
        (2, format!("{} 1 -0.5 1.0", &lines[1].split_whitespace().take(3).collect::<Vec<_>>().join(" ")), "finite and >= 0"),
        (2, format!("{} 1 nan 1.0", &lines[1].split_whitespace().take(3).collect::<Vec<_>>().join(" ")), "finite and >= 0"),
        (2, "49.0 nan 110.0 1 0.5 1.0".to_string(), "non-finite coordinate"),
        (2, "49.0 8.4 110.0 0 nan nan".to_string(), "must read nan"),
        (2, "49.0 8.4 inf 1 0.5 1.0".to_string(), "non-finite value"),
    ];
    for (line, text, expected) in cases {
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[line - 1] = text;
        std::fs::write(&g, l.join("\n") + "\n").expect("write");
        let err = KittiSource::open(&dir, "00", &KittiOptions::default()).expect_err(expected).to_string();
        assert!(err.contains(&format!("00.txt:{line}: ")) && err.contains(expected), "{expected}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------
// the stream engine

fn model() -> DapPose {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/model_tiny_vig.safetensors");
    DapPose::load(&p).expect("fixture model")
}

#[test]
fn engine_carries_the_accuracy_and_drops_hostile_covariances() {
    let model = model();
    let (h, w) = (model.config.image_height, model.config.image_width);
    let frames = 14usize;
    let frame_ns = |k: usize| BASE as i64 + k as i64 * 100_000_000;
    let sigma = |k: usize| (0.5 + 0.1 * k as f64, 1.0 + 0.2 * k as f64);
    let hostile: BTreeMap<usize, GnssCovariance> = BTreeMap::from([
        (5, GnssCovariance { covariance: [f64::NAN; 9], covariance_type: 2 }),
        (7, GnssCovariance { covariance: [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], covariance_type: 2 }),
        (9, GnssCovariance::diagonal(1e5, 1.0)),
    ]);
    let mut events = Vec::new();
    for n in 0..(frames - 1) * 10 + 1 {
        let t = n as f64 * 0.01;
        events.push(Event::Imu { stamp_ns: BASE as i64 + n as i64 * 10_000_000, accel: [0.1 * t.sin(), 0.0, 9.81], gyro: [0.0, 0.0, 0.05 * t.cos()] });
    }
    for k in 0..frames {
        let (sh, sv) = sigma(k);
        let covariance = match k {
            3 => None, // a fix without a stated accuracy
            _ => Some(hostile.get(&k).copied().unwrap_or(GnssCovariance::diagonal(sh, sv))),
        };
        let lat = 49.0 + 1e-5 * k as f64;
        events.push(Event::Gnss { stamp_ns: frame_ns(k), lat, lon: 8.4, alt: 110.0, status: GNSS_STATUS_FIX, covariance });
        let data: Vec<u8> = (0..h * w * 3).map(|i| ((i * 7 + k * 13) % 251) as u8).collect();
        events.push(Event::Image {
            stamp_ns: frame_ns(k),
            width: w as u32,
            height: h as u32,
            encoding: dap_runtime::input::ImageEncoding::Rgb8,
            step: 3 * w as u32,
            data,
        });
    }
    events.sort_by_key(|e| (e.stamp_ns(), e.kind()));
    let mut engine = Engine::new(&model, EngineOptions::default());
    let mut out = Vec::new();
    for e in &events {
        out.extend(engine.push(e).expect("push"));
    }
    out.extend(engine.finish().expect("finish"));
    assert_eq!(out.len(), frames);
    assert_eq!(engine.warning_counts().get(&WarningKind::GnssBadCovariance), Some(&3));
    assert_eq!(engine.stats().gnss_dropped, 3);
    let warnings = engine.take_warnings();
    let bad: Vec<&str> = warnings.iter().filter(|w| w.kind == WarningKind::GnssBadCovariance).map(|w| w.message.as_str()).collect();
    assert!(bad[0].contains("non-finite") && bad[1].contains("outside") && bad[2].contains("outside"), "{bad:?}");
    let stated = |k: usize| {
        let (sh, sv) = sigma(k);
        GnssCovariance::diagonal(sh, sv)
    };
    for f in &out[1..] {
        let k = f.frame;
        // a dropped fix leaves a gap: the positions around it are interpolated, and so are
        // their covariances; the fix without one (frame 3) states nothing
        let expect = |j: usize| -> Option<GnssCovariance> {
            if j == 3 {
                None
            } else if hostile.contains_key(&j) {
                let (a, b) = (stated(j - 1).covariance, stated(j + 1).covariance);
                let mut c = [0.0; 9];
                for i in 0..9 {
                    c[i] = a[i] + (b[i] - a[i]) * 0.5;
                }
                Some(GnssCovariance { covariance: c, covariance_type: COVARIANCE_TYPE_DIAGONAL_KNOWN })
            } else {
                Some(stated(j))
            }
        };
        assert!(f.gnss_valid, "frame {k}: positions around a dropped fix are interpolated");
        for (end, j) in [(0, k - 1), (1, k)] {
            match (f.gnss_accuracy[end], expect(j)) {
                (Some(a), Some(b)) => {
                    for i in 0..9 {
                        assert!((a.covariance[i] - b.covariance[i]).abs() < 1e-9, "frame {k} end {end}: {a:?} vs {b:?}");
                    }
                    assert_eq!(a.covariance_type, b.covariance_type);
                }
                (a, b) => assert_eq!(a, b, "frame {k} end {end}"),
            }
        }
    }
    assert_eq!(out[0].gnss_accuracy, [None, None]);
}
