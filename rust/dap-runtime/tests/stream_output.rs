//! Stream outputs: KITTI / TUM files and the PoseStamped MCAP written from engine results
//! and read back (mcap crate; tests/test_stream.py reads it with mcap_ros2 too).

mod stream_common;

use std::io::Cursor;

use dap_runtime::stream::output::{frame_record, quaternion_xyzw, POSE_STAMPED_DEF};
use dap_runtime::stream::{EngineOptions, PoseFormat, PoseMcapWriter, PoseWriter};
use stream_common::*;

#[test]
fn pose_files_and_mcap_round_trip() {
    let model = fixture_model("tiny_vig");
    let s = Synth::new(12, 20, 36, 21, false, Signal::Smooth);
    let (out, _) = run_engine(&model, &s.events(1, true), EngineOptions::default());
    assert_eq!(out.len(), 12);

    let mut kitti = PoseWriter::new(Vec::new(), PoseFormat::Kitti);
    let mut tum = PoseWriter::new(Vec::new(), PoseFormat::Tum);
    let mut mcap = PoseMcapWriter::new(Cursor::new(Vec::new()), "/dap/pose", "map").expect("writer");
    for f in &out {
        kitti.write(f).expect("kitti");
        tum.write(f).expect("tum");
        mcap.write(f.stamp_ns, &f.pose).expect("mcap");
    }
    let kitti = String::from_utf8(kitti.into_inner()).expect("utf8");
    let rows: Vec<Vec<f64>> = kitti.lines().map(|l| l.split(' ').map(|v| v.parse().expect("number")).collect()).collect();
    assert_eq!(rows.len(), 12);
    for (row, f) in rows.iter().zip(&out) {
        assert_eq!(row.len(), 12);
        let m = f.pose.to_homogeneous();
        for (i, v) in row.iter().enumerate() {
            assert!((v - m[(i / 4, i % 4)]).abs() <= 1e-9 * (1.0 + v.abs()));
        }
    }
    let tum = String::from_utf8(tum.into_inner()).expect("utf8");
    let mut lines = tum.lines();
    assert_eq!(lines.next(), Some("# timestamp tx ty tz qx qy qz qw"));
    for (line, f) in lines.zip(&out) {
        let v: Vec<&str> = line.split(' ').collect();
        assert_eq!(v.len(), 8);
        assert_eq!(v[0], format!("{}.{:09}", f.stamp_ns / 1_000_000_000, f.stamp_ns % 1_000_000_000));
        let qw: f64 = v[7].parse().expect("qw");
        assert!(qw >= 0.0);
    }

    let bytes = mcap.finish().expect("finish").into_inner();
    let mut n = 0usize;
    for (msg, f) in mcap::MessageStream::new(&bytes).expect("stream").zip(&out) {
        let msg = msg.expect("message");
        assert_eq!(msg.channel.topic, "/dap/pose");
        assert_eq!(msg.channel.message_encoding, "cdr");
        let schema = msg.channel.schema.as_ref().expect("schema");
        assert_eq!(schema.name, "geometry_msgs/msg/PoseStamped");
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(&schema.data[..], POSE_STAMPED_DEF.as_bytes());
        assert_eq!(msg.log_time, f.stamp_ns as u64);
        let d = &msg.data;
        let sec = i32::from_le_bytes(d[4..8].try_into().expect("sec"));
        let nsec = u32::from_le_bytes(d[8..12].try_into().expect("nsec"));
        assert_eq!(sec as i64 * 1_000_000_000 + nsec as i64, f.stamp_ns);
        assert_eq!(&d[16..20], b"map\0");
        let read = |i: usize| f64::from_le_bytes(d[20 + 8 * i..28 + 8 * i].try_into().expect("f64"));
        let t = f.pose.translation.vector;
        let q = quaternion_xyzw(&f.pose);
        assert_eq!([read(0), read(1), read(2)], [t.x, t.y, t.z]);
        assert_eq!([read(3), read(4), read(5), read(6)], q);
        n += 1;
    }
    assert_eq!(n, 12);

    // the JSON-lines record
    let rec = frame_record(&out[7]);
    assert_eq!(rec["frame"], 7);
    assert_eq!(rec["pose"].as_array().map(|a| a.len()), Some(12));
    assert_eq!(rec["relative"].as_array().map(|a| a.len()), Some(6));
    let sv = rec["shift_v"].as_i64().expect("shift_v");
    assert!((rec["shift_v_s"].as_f64().expect("s") - sv as f64 * 0.01).abs() < 1e-12);
    assert!(rec["timings_ms"]["total"].as_f64().expect("total") >= 0.0);
    assert!(frame_record(&out[0])["relative"].is_null());
}
