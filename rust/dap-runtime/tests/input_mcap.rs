//! MCAP input: the converter's fixtures (zstd / lz4 / uncompressed chunks), agreement with the
//! KITTI folder they were made from, topic selection, and bad files (truncated, garbage,
//! corrupt chunks, byte flips: errors, never panics).

mod input_common;

use std::collections::BTreeMap;
use std::path::Path;

use dap_runtime::input::image;
use dap_runtime::input::mcap_reader::{list_channels, MessageType};
use dap_runtime::input::{
    Event, EventKind, ImageEncoding, InputError, KittiOptions, KittiSource, McapSource, Source, TopicOptions,
    CONVERTER_BASE_EPOCH_NS,
};
use input_common::{fixture, scratch};

/// Equal event lists, reporting the first difference briefly (events hold whole images).
fn assert_events_eq(a: &[Event], b: &[Event], what: &str) {
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let same = match (x, y) {
            // NaN coordinates of outages
            (Event::Gnss { .. }, Event::Gnss { .. }) => format!("{x:?}") == format!("{y:?}"),
            _ => x == y,
        };
        assert!(same, "{what}: event {i} differs: {:?} @ {} vs {:?} @ {}", x.kind(), x.stamp_ns(), y.kind(), y.stamp_ns());
    }
    assert_eq!(a.len(), b.len(), "{what}: event counts");
}

fn events(src: &McapSource) -> Vec<Event> {
    src.events().collect::<Result<Vec<_>, _>>().expect("all events decode")
}

fn kitti(delay_ns: i64, max_frames: Option<usize>) -> KittiSource {
    let opts = KittiOptions { imu_delay_ns: delay_ns, max_frames };
    KittiSource::open(&fixture("kitti"), "00", &opts).expect("kitti fixture")
}

fn same_f64(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

/// MCAP events equal the KITTI folder's, stamps shifted by the converter's base epoch;
/// images compared through `cmp_image`.
fn assert_same_stream(mcap: &[Event], folder: &[Event], cmp_image: impl Fn(&Event, &Event)) {
    assert_eq!(mcap.len(), folder.len(), "event counts");
    for (i, (m, k)) in mcap.iter().zip(folder).enumerate() {
        assert_eq!(m.kind(), k.kind(), "event {i}");
        assert_eq!(m.stamp_ns() - CONVERTER_BASE_EPOCH_NS, k.stamp_ns(), "event {i} stamp");
        match (m, k) {
            (Event::Imu { accel: a1, gyro: g1, .. }, Event::Imu { accel: a2, gyro: g2, .. }) => {
                assert_eq!((a1, g1), (a2, g2), "IMU event {i} values");
            }
            (Event::Gnss { lat, lon, alt, status, .. }, Event::Gnss { lat: l2, lon: o2, alt: a2, status: s2, .. }) => {
                assert!(same_f64(*lat, *l2) && same_f64(*lon, *o2) && same_f64(*alt, *a2), "GNSS event {i}");
                assert_eq!(status, s2, "GNSS event {i} status");
            }
            _ => cmp_image(m, k),
        }
    }
}

#[test]
fn png_zstd_fixture_equals_the_kitti_folder() {
    let path = fixture("seq00_png_zstd.mcap");
    let src = McapSource::open(&path, &TopicOptions::default()).expect("open");
    let t = src.topics();
    assert_eq!((t.image.as_str(), t.imu.as_str(), t.gnss.as_deref()), ("/camera/image_raw/compressed", "/imu/data", Some("/gnss/fix")));
    assert_eq!(t.image_type, MessageType::CompressedImage);
    assert_eq!(src.message_count("/imu/data"), Some(111));
    let got = events(&src);
    let mut counts = BTreeMap::new();
    for e in &got {
        *counts.entry(e.kind()).or_insert(0) += 1;
    }
    assert_eq!(counts, BTreeMap::from([(EventKind::Imu, 111), (EventKind::Gnss, 12), (EventKind::Image, 12)]));
    // log-time order with ties IMU, GNSS, image
    for w in got.windows(2) {
        assert!((w[0].stamp_ns(), w[0].kind()) < (w[1].stamp_ns(), w[1].kind()), "{:?} before {:?}", w[0].kind(), w[1].kind());
    }
    let outages: Vec<bool> = got.iter().filter(|e| e.kind() == EventKind::Gnss).map(Event::is_gnss_outage).collect();
    assert_eq!(outages.iter().filter(|&&o| o).count(), 2);
    assert!(outages[4] && outages[5]);
    let folder: Vec<Event> = kitti(0, None).events().collect::<Result<_, _>>().expect("folder events");
    assert_same_stream(&got, &folder, |m, k| {
        // the PNG file's own bytes
        assert_eq!(m, &match k.clone() {
            Event::Image { data, .. } => Event::Image {
                stamp_ns: m.stamp_ns(),
                width: 0,
                height: 0,
                encoding: ImageEncoding::Png,
                step: 0,
                data,
            },
            other => other,
        });
    });
}

#[test]
fn raw_lz4_fixture_with_imu_delay() {
    let path = fixture("seq00_raw_lz4.mcap");
    let src = McapSource::open(&path, &TopicOptions::default()).expect("open");
    assert_eq!(src.topics().image, "/camera/image_raw");
    assert_eq!(src.topics().image_type, MessageType::Image);
    let got = events(&src);
    let folder: Vec<Event> = kitti(30_000_000, None).events().collect::<Result<_, _>>().expect("folder");
    assert_same_stream(&got, &folder, |m, k| {
        let Event::Image { width, height, encoding, step, .. } = m else { panic!("not an image") };
        assert_eq!((*width, *height, *encoding, *step), (32, 16, ImageEncoding::Rgb8, 96));
        let a = image::decode_event(m).expect("image").expect("raw decodes");
        let b = image::decode_event(k).expect("image").expect("png decodes");
        assert_eq!(a, b, "raw rgb8 equals the decoded PNG");
    });
}

#[test]
fn jpeg_uncompressed_fixture_with_negative_delay() {
    let path = fixture("seq00_jpeg_none.mcap");
    let src = McapSource::open(&path, &TopicOptions::default()).expect("open");
    let got = events(&src);
    let folder: Vec<Event> = kitti(-20_000_000, Some(4)).events().collect::<Result<_, _>>().expect("folder");
    assert_eq!(folder.iter().filter(|e| e.kind() == EventKind::Imu).count(), 31);
    assert_same_stream(&got, &folder, |m, k| {
        let Event::Image { encoding, .. } = m else { panic!("not an image") };
        assert_eq!(*encoding, ImageEncoding::Jpeg);
        let a = image::decode_event(m).expect("image").expect("jpeg decodes");
        let b = image::decode_event(k).expect("image").expect("png decodes");
        assert_eq!((a.width, a.height), (b.width, b.height));
    });
}

#[test]
fn source_open_picks_the_kind() {
    let s = Source::open(&fixture("seq00_png_zstd.mcap"), &TopicOptions::default(), &KittiOptions::default()).expect("mcap");
    assert!(matches!(s, Source::Mcap(_)), "{}", s.describe());
    assert_eq!(s.events().count(), 135);
    let k = Source::open(&fixture("kitti/sequences/00"), &TopicOptions::default(), &KittiOptions::default()).expect("kitti");
    assert!(matches!(k, Source::Kitti(_)), "{}", k.describe());
    assert_eq!(k.events().count(), 135);
}

#[test]
fn channels_and_topic_flags() {
    let path = fixture("seq00_png_zstd.mcap");
    let chans = list_channels(&path).expect("channels");
    let names: Vec<(&str, &str)> = chans.iter().map(|c| (c.topic.as_str(), c.schema.as_str())).collect();
    assert_eq!(
        names,
        vec![
            ("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
            ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
            ("/imu/data", "sensor_msgs/msg/Imu"),
        ]
    );
    // explicit topics
    let opts = TopicOptions { image: Some("/camera/image_raw/compressed".into()), imu: Some("/imu/data".into()), gnss: Some("/gnss/fix".into()) };
    assert!(McapSource::open(&path, &opts).is_ok());
    // a topic that is not there: error names it and lists the channels
    let opts = TopicOptions { imu: Some("/imu/raw".into()), ..Default::default() };
    let err = McapSource::open(&path, &opts).err().expect("missing topic").to_string();
    assert!(err.contains("/imu/raw") && err.contains("/imu/data [sensor_msgs/msg/Imu, 111 messages]"), "{err}");
    // a topic of the wrong type
    let opts = TopicOptions { image: Some("/imu/data".into()), ..Default::default() };
    let err = McapSource::open(&path, &opts).err().expect("wrong type").to_string();
    assert!(err.contains("camera topic /imu/data has type"), "{err}");
}

// ---------------------------------------------------------------------------------------
// crafted files (written with the mcap crate, payloads copied from the fixtures)

/// (topic, schema name, payload) of the first messages of each fixture topic.
fn payloads() -> Vec<(String, String, u64, Vec<u8>)> {
    let bytes = std::fs::read(fixture("seq00_png_zstd.mcap")).expect("fixture");
    mcap::MessageStream::new(&bytes)
        .expect("stream")
        .map(|m| m.expect("message"))
        .map(|m| {
            let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            (m.channel.topic.clone(), schema, m.log_time, m.data.into_owned())
        })
        .collect()
}

/// Write `messages` (topic, schema, encoding, log time, payload) to an MCAP file.
fn write_mcap(path: &Path, opts: mcap::WriteOptions, messages: &[(String, String, &str, u64, Vec<u8>)]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut w = opts.create(file).expect("writer");
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    for (seq, (topic, schema, encoding, log_time, data)) in messages.iter().enumerate() {
        let id = match channels.get(topic) {
            Some(&id) => id,
            None => {
                let sid = w.add_schema(schema, "ros2msg", b"").expect("schema");
                let id = w.add_channel(sid, topic, encoding, &BTreeMap::new()).expect("channel");
                channels.insert(topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader { channel_id: id, sequence: seq as u32, log_time: *log_time, publish_time: *log_time };
        w.write_to_known_channel(&header, data).expect("write");
    }
    w.finish().expect("finish");
}

fn retopic(ps: &[(String, String, u64, Vec<u8>)], f: impl Fn(&str) -> Option<String>) -> Vec<(String, String, &'static str, u64, Vec<u8>)> {
    ps.iter().filter_map(|(t, s, lt, d)| f(t).map(|t| (t, s.clone(), "cdr", *lt, d.clone()))).collect()
}

#[test]
fn topic_detection_errors() {
    let dir = scratch("topics");
    let ps = payloads();
    // two camera topics: ambiguous without a flag, fine with one
    let two = dir.join("two_cameras.mcap");
    let mut msgs = retopic(&ps, |t| Some(t.to_string()));
    msgs.extend(retopic(&ps, |t| (t == "/camera/image_raw/compressed").then(|| "/cam_b/compressed".to_string())));
    write_mcap(&two, mcap::WriteOptions::new(), &msgs);
    let err = McapSource::open(&two, &TopicOptions::default()).err().expect("ambiguous").to_string();
    assert!(err.contains("2 camera topics") && err.contains("/cam_b/compressed") && err.contains("--image-topic"), "{err}");
    let opts = TopicOptions { image: Some("/cam_b/compressed".into()), ..Default::default() };
    let src = McapSource::open(&two, &opts).expect("with flag");
    assert_eq!(src.events().filter(|e| matches!(e, Ok(Event::Image { .. }))).count(), 12);
    // no IMU: a clear error listing what the file has
    let no_imu = dir.join("no_imu.mcap");
    write_mcap(&no_imu, mcap::WriteOptions::new(), &retopic(&ps, |t| (t != "/imu/data").then(|| t.to_string())));
    let err = McapSource::open(&no_imu, &TopicOptions::default()).err().expect("no imu").to_string();
    assert!(err.contains("no IMU topic") && err.contains("sensor_msgs/msg/Imu") && err.contains("/gnss/fix ["), "{err}");
    // no GNSS: fine
    let no_gnss = dir.join("no_gnss.mcap");
    write_mcap(&no_gnss, mcap::WriteOptions::new(), &retopic(&ps, |t| (t != "/gnss/fix").then(|| t.to_string())));
    let src = McapSource::open(&no_gnss, &TopicOptions::default()).expect("no gnss");
    assert_eq!(src.topics().gnss, None);
    assert_eq!(src.events().count(), 123);
    // a non-CDR channel
    let json = dir.join("json.mcap");
    let mut msgs = retopic(&ps, |t| Some(t.to_string()));
    for m in msgs.iter_mut().filter(|m| m.0 == "/imu/data") {
        m.2 = "json";
    }
    write_mcap(&json, mcap::WriteOptions::new(), &msgs);
    let err = McapSource::open(&json, &TopicOptions::default()).err().expect("json").to_string();
    assert!(err.contains("message encoding \"json\""), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unchunked_and_unindexed_files() {
    let dir = scratch("unchunked");
    let ps = payloads();
    let msgs = retopic(&ps, |t| Some(t.to_string()));
    let reference: Vec<Event> = events(&McapSource::open(&fixture("seq00_png_zstd.mcap"), &Default::default()).expect("fixture"));
    // no chunks (linear path)
    let plain = dir.join("plain.mcap");
    write_mcap(&plain, mcap::WriteOptions::new().use_chunks(false), &msgs);
    assert_events_eq(&events(&McapSource::open(&plain, &Default::default()).expect("plain")), &reference, "unchunked");
    // chunked, lz4, but without summary records (channels found by a linear pass)
    let bare = dir.join("bare.mcap");
    let opts = mcap::WriteOptions::new().compression(Some(mcap::Compression::Lz4)).emit_summary_records(false).emit_statistics(false);
    write_mcap(&bare, opts, &msgs);
    assert_events_eq(&events(&McapSource::open(&bare, &Default::default()).expect("bare")), &reference, "no summary records");
    // chunked with messages out of log-time order: the index sorts them
    let mut shuffled = msgs.clone();
    shuffled.reverse();
    let rev = dir.join("reversed.mcap");
    write_mcap(&rev, mcap::WriteOptions::new().chunk_size(Some(4096)), &shuffled);
    let got = events(&McapSource::open(&rev, &Default::default()).expect("reversed"));
    let stamps: Vec<i64> = got.iter().map(Event::stamp_ns).collect();
    assert_eq!(got.len(), reference.len());
    let sorted = {
        let mut s = stamps.clone();
        s.sort();
        s
    };
    assert_eq!(stamps, sorted, "indexed reading yields log-time order");
    // unchunked and out of order: a clear error (nothing to sort with)
    let rev_plain = dir.join("reversed_plain.mcap");
    write_mcap(&rev_plain, mcap::WriteOptions::new().use_chunks(false), &shuffled);
    let src = McapSource::open(&rev_plain, &Default::default()).expect("opens");
    let err = src.events().find_map(|e| e.err()).expect("order error").to_string();
    assert!(err.contains("not in log-time order"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------
// bad files

fn open_err(path: &Path) -> String {
    match McapSource::open(path, &TopicOptions::default()) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn truncated_and_garbage_files_are_errors() {
    let dir = scratch("bad");
    let bytes = std::fs::read(fixture("seq00_png_zstd.mcap")).expect("fixture");
    for cut in [0, 4, 8, 100, bytes.len() / 3, bytes.len() / 2, bytes.len() - 30, bytes.len() - 1] {
        let p = dir.join(format!("cut{cut}.mcap"));
        std::fs::write(&p, &bytes[..cut]).expect("write");
        let err = open_err(&p);
        let expected = if cut < 8 { "not an MCAP file" } else { "truncated MCAP file" };
        assert!(err.contains(expected), "cut {cut}: {err}");
    }
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, (0..5000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect::<Vec<_>>()).expect("write");
    assert!(open_err(&garbage).contains("not an MCAP file"));
    let missing = dir.join("missing.mcap");
    let err = McapSource::open(&missing, &TopicOptions::default()).err().expect("missing");
    assert!(matches!(err, InputError::Io { .. }), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn corrupt_chunks_are_errors() {
    let dir = scratch("chunks");
    for name in ["seq00_png_zstd.mcap", "seq00_raw_lz4.mcap", "seq00_jpeg_none.mcap"] {
        let mut bytes = std::fs::read(fixture(name)).expect("fixture");
        let summary = mcap::Summary::read(&bytes).expect("summary").expect("has summary");
        let chunk = &summary.chunk_indexes[0];
        let start = chunk.compressed_data_offset().expect("offset") as usize;
        let len = chunk.compressed_size as usize;
        bytes[start..start + len].iter_mut().for_each(|b| *b = 0xff);
        let p = dir.join(name);
        std::fs::write(&p, &bytes).expect("write");
        let src = McapSource::open(&p, &TopicOptions::default()).expect("summary intact: opens");
        let results: Vec<_> = src.events().collect();
        let err = results.iter().find_map(|r| r.as_ref().err()).unwrap_or_else(|| panic!("{name}: no error"));
        println!("{name}: {err}");
        assert!(results.last().is_some_and(|r| r.is_err()), "{name}: iteration stops at the error");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn byte_flips_never_panic() {
    let dir = scratch("flips");
    let p = dir.join("flipped.mcap");
    for name in ["seq00_png_zstd.mcap", "seq00_raw_lz4.mcap", "seq00_jpeg_none.mcap"] {
        let orig = std::fs::read(fixture(name)).expect("fixture");
        let mut outcomes = [0usize; 3]; // open error, event error, clean
        let mut pos = 3usize;
        while pos < orig.len() {
            let mut bytes = orig.clone();
            bytes[pos] ^= 0x5a;
            bytes[(pos * 7 + 1) % orig.len()] ^= 0xa5;
            std::fs::write(&p, &bytes).expect("write");
            match McapSource::open(&p, &TopicOptions::default()) {
                Err(_) => outcomes[0] += 1,
                Ok(src) => {
                    let mut failed = false;
                    for ev in src.events() {
                        match ev {
                            Err(_) => failed = true,
                            Ok(ev) => {
                                if let Some(Err(_)) = image::decode_event(&ev) {
                                    failed = true;
                                }
                            }
                        }
                    }
                    outcomes[if failed { 1 } else { 2 }] += 1;
                }
            }
            pos += 131;
        }
        println!("{name}: {} flips: {} open errors, {} stream errors, {} read through", outcomes.iter().sum::<usize>(), outcomes[0], outcomes[1], outcomes[2]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
