//! Hostile MCAP files (issue 12), each made here from a minimal hand-built file: record
//! lengths that wrap, short records, huge declared chunk sizes, zstd / lz4 decompression
//! bombs, altered chunk bytes (CRC), in files with and without a chunk index. Each must give
//! an error naming the problem (or the documented degradation), never a panic, and memory
//! stays bounded (peak RSS checked at the end).

mod input_common;

use std::path::{Path, PathBuf};

use dap_runtime::input::{Event, McapSource, TopicOptions};
use input_common::{fixture, peak_rss, scratch};

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

fn rec(op: u8, body: &[u8]) -> Vec<u8> {
    let mut out = vec![op];
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
    out
}

fn string(s: &str) -> Vec<u8> {
    let mut out = (s.len() as u32).to_le_bytes().to_vec();
    out.extend_from_slice(s.as_bytes());
    out
}

fn header() -> Vec<u8> {
    rec(0x01, &[string("ros2"), string("hostile-test")].concat())
}

fn schema(id: u16, name: &str) -> Vec<u8> {
    rec(0x03, &[id.to_le_bytes().to_vec(), string(name), string("ros2msg"), 0u32.to_le_bytes().to_vec()].concat())
}

fn channel(id: u16, schema_id: u16, topic: &str) -> Vec<u8> {
    let body =
        [id.to_le_bytes().to_vec(), schema_id.to_le_bytes().to_vec(), string(topic), string("cdr"), 0u32.to_le_bytes().to_vec()]
            .concat();
    rec(0x04, &body)
}

fn message(channel: u16, seq: u32, t: u64, data: &[u8]) -> Vec<u8> {
    let body = [
        channel.to_le_bytes().to_vec(),
        seq.to_le_bytes().to_vec(),
        t.to_le_bytes().to_vec(),
        t.to_le_bytes().to_vec(),
        data.to_vec(),
    ]
    .concat();
    rec(0x05, &body)
}

/// A chunk record holding `compressed`, declaring `uncompressed_size` and `crc`.
fn chunk(compression: &str, compressed: &[u8], uncompressed_size: u64, crc: u32) -> Vec<u8> {
    let body = [
        0u64.to_le_bytes().to_vec(),
        u64::MAX.to_le_bytes().to_vec(),
        uncompressed_size.to_le_bytes().to_vec(),
        crc.to_le_bytes().to_vec(),
        string(compression),
        (compressed.len() as u64).to_le_bytes().to_vec(),
        compressed.to_vec(),
    ]
    .concat();
    rec(0x06, &body)
}

/// A file without summary or index: magic, `records`, data end, footer, magic.
fn unindexed(records: &[Vec<u8>]) -> Vec<u8> {
    let mut out = MAGIC.to_vec();
    for r in records {
        out.extend_from_slice(r);
    }
    out.extend(rec(0x0F, &0u32.to_le_bytes()));
    out.extend(rec(0x02, &[0u8; 20]));
    out.extend_from_slice(MAGIC);
    out
}

/// The first IMU and camera payloads of a fixture (valid CDR).
fn payloads() -> (Vec<u8>, Vec<u8>) {
    let bytes = std::fs::read(fixture("seq00_png_zstd.mcap")).expect("fixture");
    let mut imu = None;
    let mut image = None;
    for m in mcap::MessageStream::new(&bytes).expect("stream") {
        let m = m.expect("message");
        match m.channel.topic.as_str() {
            "/imu/data" if imu.is_none() => imu = Some(m.data.into_owned()),
            "/camera/image_raw/compressed" if image.is_none() => image = Some(m.data.into_owned()),
            _ => {}
        }
    }
    (imu.expect("imu"), image.expect("image"))
}

/// Schemas, channels and a few messages: a valid stream (channel 1 IMU, 2 camera).
fn stream_records() -> Vec<Vec<u8>> {
    let (imu, image) = payloads();
    let mut out = vec![
        schema(1, "sensor_msgs/msg/Imu"),
        schema(2, "sensor_msgs/msg/CompressedImage"),
        channel(1, 1, "/imu/data"),
        channel(2, 2, "/camera/image_raw/compressed"),
    ];
    for i in 0..3u32 {
        out.push(message(1, i, 1000 + u64::from(i), &imu));
    }
    out.push(message(2, 3, 1003, &image));
    out
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write");
    p
}

/// Open and read every event: the first error as text, or None if all went well.
fn outcome(path: &Path) -> Option<String> {
    let src = match McapSource::open(path, &TopicOptions::default()) {
        Ok(s) => s,
        Err(e) => return Some(e.to_string()),
    };
    let result = src.events().find_map(|e| e.err().map(|e| e.to_string()));
    result
}

fn expect_error(path: &Path, needles: &[&str]) {
    let err = outcome(path).unwrap_or_else(|| panic!("{}: read without error", path.display()));
    println!("{}: {err}", path.file_name().unwrap_or_default().to_string_lossy());
    for n in needles {
        assert!(err.contains(n), "{err:?} lacks {n:?}");
    }
}

fn events_of(path: &Path) -> Vec<Event> {
    let src = McapSource::open(path, &TopicOptions::default()).expect("opens");
    src.events().collect::<Result<Vec<_>, _>>().expect("events")
}

#[test]
fn hand_built_unindexed_file_reads() {
    let dir = scratch("hostile-ok");
    let records = [vec![header()], stream_records()].concat();
    let p = write(&dir, "ok.mcap", &unindexed(&records));
    let events = events_of(&p);
    assert_eq!(events.len(), 4);
    // the same records in an uncompressed and in a zstd chunk, with a correct CRC
    let inner: Vec<u8> = stream_records().concat();
    let crc = crc32fast::hash(&inner);
    let p = write(&dir, "chunk.mcap", &unindexed(&[header(), chunk("", &inner, inner.len() as u64, crc)]));
    assert_eq!(events_of(&p), events);
    let z = zstd::bulk::compress(&inner, 3).expect("zstd");
    let p = write(&dir, "zstd.mcap", &unindexed(&[header(), chunk("zstd", &z, inner.len() as u64, crc)]));
    assert_eq!(events_of(&p), events);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn wrapping_and_short_record_lengths_are_errors() {
    let dir = scratch("hostile-len");
    let stream = stream_records();
    // a message record whose length is near 2^64 (wraps when 9 is added)
    let mut bad = message(1, 9, 2000, &[1, 2, 3]);
    bad[1..9].copy_from_slice(&(u64::MAX - 4).to_le_bytes());
    let p = write(&dir, "wrap.mcap", &unindexed(&[vec![header()], stream.clone(), vec![bad.clone()]].concat()));
    expect_error(&p, &["claims 18446744073709551611 bytes but only"]);
    // the same inside an uncompressed chunk
    let inner = [stream.concat(), bad].concat();
    let p = write(&dir, "wrap_in_chunk.mcap", &unindexed(&[header(), chunk("", &inner, inner.len() as u64, 0)]));
    expect_error(&p, &["chunk (at file offset", "claims 18446744073709551611 bytes"]);
    // a file cut inside a record, end magic appended: no footer where the summary reader looks
    let mut cut = [MAGIC.to_vec(), header(), stream.concat(), vec![0x05, 1, 0, 0, 0]].concat();
    cut.extend(rec(0x0F, &0u32.to_le_bytes())[..5].iter());
    cut.extend_from_slice(MAGIC);
    let p = write(&dir, "short.mcap", &cut);
    expect_error(&p, &["reading the summary", "Footer record couldn't be found"]);
    // a message body shorter than its header
    let p = write(&dir, "short_message.mcap", &unindexed(&[vec![header()], stream.clone(), vec![rec(0x05, &[1, 0, 0])]].concat()));
    expect_error(&p, &["opcode 0x05"]);
    // a too-short attachment record (the crate's parser slices body.len() - 4): skipped
    // unparsed, as every record kind the runtime does not use
    let p = write(&dir, "short_attachment.mcap", &unindexed(&[vec![header(), rec(0x09, &[0, 1])], stream.clone()].concat()));
    assert_eq!(events_of(&p).len(), 4, "short attachment skipped");
    // a chunk whose compressed size runs past its record, and one with a huge declared size
    let mut c = chunk("", &[0u8; 16], 16, 0);
    let n = c.len();
    c[n - 24..n - 16].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    let p = write(&dir, "chunk_len.mcap", &unindexed(&[header(), c]));
    expect_error(&p, &["corrupt chunk header"]);
    let p = write(&dir, "chunk_huge.mcap", &unindexed(&[header(), chunk("zstd", &[0u8; 16], u64::MAX - 8, 0)]));
    expect_error(&p, &["declares 18446744073709551607 bytes of records, over the 128 MiB limit"]);
    let p = write(&dir, "chunk_codec.mcap", &unindexed(&[header(), chunk("brotli", &[0u8; 16], 16, 0)]));
    expect_error(&p, &["unsupported compression \"brotli\""]);
    // messages before their channel, a channel before its schema
    let p = write(&dir, "no_channel.mcap", &unindexed(&[header(), message(7, 0, 1, &[0; 8])]));
    expect_error(&p, &["message on channel 7, which no channel record before it defines"]);
    let p = write(&dir, "no_schema.mcap", &unindexed(&[header(), channel(1, 9, "/imu/data")]));
    expect_error(&p, &["names schema 9"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn decompression_bombs_stop_at_the_declared_size() {
    let dir = scratch("hostile-bomb");
    // 400 MB of zeros compress to a few KB (zstd) / ~1.6 MB (lz4); the chunk declares 1 MB
    let zeros = vec![0u8; 400 << 20];
    let z = zstd::bulk::compress(&zeros, 1).expect("zstd");
    let mut enc = lz4::EncoderBuilder::new().build(Vec::new()).expect("lz4");
    std::io::Write::write_all(&mut enc, &zeros).expect("lz4 write");
    let (l, r) = enc.finish();
    r.expect("lz4 finish");
    drop(zeros);
    let before = peak_rss();
    let p = write(&dir, "zstd_bomb.mcap", &unindexed(&[header(), chunk("zstd", &z, 1 << 20, 0)]));
    expect_error(&p, &["zstd data does not decompress to the declared 1048576 bytes"]);
    let p = write(&dir, "lz4_bomb.mcap", &unindexed(&[header(), chunk("lz4", &l, 1 << 20, 0)]));
    expect_error(&p, &["decompresses to more than the 1048576 bytes it declares"]);
    // a chunk that declares the limit exactly but holds less
    let p = write(&dir, "zstd_short.mcap", &unindexed(&[header(), chunk("zstd", &zstd::bulk::compress(&[0u8; 100], 1).unwrap(), 1000, 0)]));
    expect_error(&p, &["declares 1000 bytes of records but holds 100"]);
    let rise = peak_rss().saturating_sub(before);
    assert!(rise < 300 << 20, "peak RSS rose by {rise} bytes reading the bombs");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Offset of the first IMU payload byte `k` in `bytes` (the payload is unique in the file).
fn find(bytes: &[u8], needle: &[u8]) -> usize {
    bytes.windows(needle.len()).position(|w| w == needle).expect("payload in file")
}

#[test]
fn altered_chunk_bytes_fail_the_crc_check() {
    let dir = scratch("hostile-crc");
    let (imu, _) = payloads();
    // unindexed: an uncompressed chunk, one IMU byte altered after the CRC was computed
    let inner: Vec<u8> = stream_records().concat();
    let crc = crc32fast::hash(&inner);
    let mut file = unindexed(&[header(), chunk("", &inner, inner.len() as u64, crc)]);
    let at = find(&file, &imu) + imu.len() - 3;
    file[at] ^= 0x40;
    let p = write(&dir, "crc_linear.mcap", &file);
    expect_error(&p, &["fails its CRC check", "the recording is corrupt"]);
    // a CRC of 0 means "not computed" (spec): the altered chunk then reads
    let mut file = unindexed(&[header(), chunk("", &inner, inner.len() as u64, 0)]);
    file[at] ^= 0x40;
    let p = write(&dir, "crc_zero.mcap", &file);
    assert_eq!(events_of(&p).len(), 4);
    // indexed: written by the mcap crate (uncompressed chunks, summary, CRCs), then altered
    let p = dir.join("crc_indexed.mcap");
    {
        let f = std::io::BufWriter::new(std::fs::File::create(&p).expect("create"));
        let mut w = mcap::WriteOptions::new().compression(None).create(f).expect("writer");
        let imu_schema = w.add_schema("sensor_msgs/msg/Imu", "ros2msg", b"").expect("schema");
        let cam_schema = w.add_schema("sensor_msgs/msg/CompressedImage", "ros2msg", b"").expect("schema");
        let imu_ch = w.add_channel(imu_schema, "/imu/data", "cdr", &Default::default()).expect("channel");
        let cam_ch = w.add_channel(cam_schema, "/camera/image_raw/compressed", "cdr", &Default::default()).expect("channel");
        let (imu, image) = payloads();
        for (i, (ch, data)) in [(imu_ch, &imu), (imu_ch, &imu), (cam_ch, &image)].into_iter().enumerate() {
            let h = mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: 10 + i as u64, publish_time: 0 };
            w.write_to_known_channel(&h, data).expect("write");
        }
        w.finish().expect("finish");
    }
    assert_eq!(events_of(&p).len(), 3, "intact file reads");
    let mut bytes = std::fs::read(&p).expect("read");
    let at = find(&bytes, &imu) + imu.len() - 3;
    bytes[at] ^= 0x40;
    std::fs::write(&p, &bytes).expect("write");
    expect_error(&p, &["fails its CRC check"]);
    let _ = std::fs::remove_dir_all(&dir);
}
