//! `stream::plausibility::Guarded` (the engine behind the plausibility gate) on synthetic
//! streams: on clean input it is the engine, bit for bit; a rejected sample or fix gives
//! exactly the poses of the stream without it (docs/STREAMS.md, "Plausibility").

mod stream_common;

use dap_runtime::input::Event;
use dap_runtime::stream::plausibility::{Guarded, Limits};
use dap_runtime::stream::{EngineOptions, FrameOutput, WarningKind};
use dap_runtime::DapPose;
use stream_common::{fixture_model, run_engine, Signal, Synth};

fn run_guarded(model: &DapPose, events: &[Event], limits: Limits) -> (Vec<FrameOutput>, std::collections::BTreeMap<WarningKind, u64>) {
    let mut g = Guarded::new(model, EngineOptions::default(), limits).expect("limits");
    let mut out = Vec::new();
    for ev in events {
        out.extend(g.push(ev).expect("push"));
    }
    out.extend(g.finish().expect("finish"));
    (out, g.warning_counts())
}

fn assert_same(a: &[FrameOutput], b: &[FrameOutput], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: frames");
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.frame, x.stamp_ns), (y.frame, y.stamp_ns), "{what}");
        assert_eq!(x.relative, y.relative, "{what}: frame {}", x.frame);
        assert_eq!(x.pose, y.pose, "{what}: frame {}", x.frame);
        assert_eq!((x.shift_v, x.shift_g, x.gnss_valid, x.valid_candidates), (y.shift_v, y.shift_g, y.gnss_valid, y.valid_candidates));
    }
}

fn count(w: &std::collections::BTreeMap<WarningKind, u64>, k: WarningKind) -> u64 {
    w.get(&k).copied().unwrap_or(0)
}

/// A synthetic stream that turns (|gyro| ~0.1 rad/s), so that the IMU shows motion.
fn turning(frames: usize, seed: u64) -> Synth {
    let mut s = Synth::new(frames, 20, 36, seed, false, Signal::Smooth);
    for v in s.imu.iter_mut() {
        v[5] += 0.1;
    }
    s
}

fn imu_index(ev: &Event, s: &Synth) -> Option<usize> {
    match ev {
        Event::Imu { stamp_ns, .. } => (0..s.imu.len()).find(|&n| s.imu_stamp(n) + stream_common::BASE == *stamp_ns),
        _ => None,
    }
}

#[test]
fn on_clean_input_the_guarded_engine_is_the_engine() {
    for name in ["tiny_vig", "tiny_fuse"] {
        let model = fixture_model(name);
        let s = turning(30, 2);
        let events = s.events(0, true);
        let (a, wa) = run_engine(&model, &events, EngineOptions::default());
        let (b, wb) = run_guarded(&model, &events, Limits::default());
        assert_same(&a, &b, name);
        assert_eq!(wa, wb.into_iter().filter(|(_, v)| *v > 0).collect(), "{name}: no plausibility warning");
    }
}

#[test]
fn rejected_imu_samples_are_missing_samples() {
    let model = fixture_model("tiny_vig");
    let s = turning(30, 3);
    let events = s.events(0, true);
    // one second of 1e30 on all six channels / gyro 1e300 (inf in f32) / one accel 200 m/s^2
    for (lo, hi, edit) in [
        (100usize, 200usize, (|v: &mut [f64; 6]| *v = [1e30; 6]) as fn(&mut [f64; 6])),
        (100, 200, |v: &mut [f64; 6]| v[3..].copy_from_slice(&[1e300; 3])),
        (150, 151, |v: &mut [f64; 6]| v[1] = -200.0),
    ] {
        let mut bad = s.clone();
        for v in &mut bad.imu[lo..hi] {
            edit(v);
        }
        let (got, w) = run_guarded(&model, &bad.events(0, true), Limits::default());
        let without: Vec<Event> = events.iter().filter(|e| !imu_index(e, &s).is_some_and(|n| (lo..hi).contains(&n))).cloned().collect();
        let (want, _) = run_engine(&model, &without, EngineOptions::default());
        assert_same(&got, &want, "out-of-range samples");
        assert_eq!(count(&w, WarningKind::ImuOutOfRange), (hi - lo) as u64);
        assert!(got.iter().all(|f| f.pose.translation.vector.iter().all(|v| v.is_finite())));
    }
}

#[test]
fn a_stuck_or_saturated_channel_loses_its_run() {
    let model = fixture_model("tiny_vig");
    let s = turning(30, 4);
    let events = s.events(0, true);
    let mut bad = s.clone();
    for v in &mut bad.imu[100..180] {
        v[3] = 30.0; // gyro x saturated for 0.8 s
    }
    let (got, w) = run_guarded(&model, &bad.events(0, true), Limits::default());
    // the whole run is missing, its first sample included
    let without: Vec<Event> = events.iter().filter(|e| !imu_index(e, &s).is_some_and(|n| (100..180).contains(&n))).cloned().collect();
    let (want, _) = run_engine(&model, &without, EngineOptions::default());
    assert_same(&got, &want, "stuck");
    assert_eq!(count(&w, WarningKind::ImuStuck), 80);
    // the rule switched off: the saturated samples are used
    let (raw, _) = run_engine(&model, &bad.events(0, true), EngineOptions::default());
    let (off, w) = run_guarded(&model, &bad.events(0, true), Limits { stuck_samples: 0, ..Limits::default() });
    assert_same(&off, &raw, "stuck rule off");
    assert_eq!(count(&w, WarningKind::ImuStuck), 0);
}

#[test]
fn implausible_fixes_are_missing_fixes() {
    let model = fixture_model("tiny_vig");
    let s = turning(30, 5);
    let gnss_at = |e: &Event, k: usize| matches!(e, Event::Gnss { stamp_ns, .. } if *stamp_ns == stream_common::BASE + s.times_ns[k]);
    let drop_fixes = |keep: &dyn Fn(usize) -> bool| -> Vec<Event> {
        s.events(0, true).into_iter().filter(|e| (0..s.frames()).all(|k| keep(k) || !gnss_at(e, k))).collect()
    };
    let without_12 = drop_fixes(&|k| k != 12);
    let (want, _) = run_engine(&model, &without_12, EngineOptions::default());
    for (edit, kind) in [
        ((|l: &mut [f64; 3]| l[0] += 9.0) as fn(&mut [f64; 3]), WarningKind::GnssSpeedOutlier), // ~1000 km and back
        (|l: &mut [f64; 3]| l[2] = 1e300, WarningKind::GnssOutOfRange),
        (|l: &mut [f64; 3]| l[0] = 91.0, WarningKind::GnssOutOfRange),
        (|l: &mut [f64; 3]| l[1] = -181.0, WarningKind::GnssOutOfRange),
    ] {
        let mut bad = s.clone();
        edit(&mut bad.lla[12]);
        let (got, w) = run_guarded(&model, &bad.events(0, true), Limits::default());
        assert_same(&got, &want, &format!("{kind}"));
        assert_eq!(count(&w, kind), 1);
    }
    // a receiver that repeats its first fix while the vehicle turns: only that fix is used
    let mut frozen = s.clone();
    let first = frozen.lla[0];
    frozen.lla.iter_mut().for_each(|l| *l = first);
    let (got, w) = run_guarded(&model, &frozen.events(0, true), Limits::default());
    let (want, _) = run_engine(&model, &drop_fixes(&|k| k == 0), EngineOptions::default());
    assert_same(&got, &want, "frozen GNSS");
    assert_eq!(count(&w, WarningKind::GnssStatic), (s.frames() - 1) as u64);
    assert!(got.iter().skip(1).all(|f| !f.gnss_valid));
    // at rest (no rotation, no vibration) a repeated fix is a fix
    let mut rest = frozen.clone();
    rest.imu.iter_mut().enumerate().for_each(|(n, v)| *v = [1e-4 * (n as f64).sin(), 1e-4 * (n as f64 * 0.9).cos(), 9.81 + 1e-4 * (n as f64).cos(), 1e-5 * (n as f64 * 0.3).sin(), 1e-5 * (n as f64 * 0.7).cos(), 1e-5 * (n as f64 * 1.1).sin()]);
    let (got, w) = run_guarded(&model, &rest.events(0, true), Limits::default());
    let (want, _) = run_engine(&model, &rest.events(0, true), EngineOptions::default());
    assert_same(&got, &want, "standing still");
    assert_eq!(count(&w, WarningKind::GnssStatic), 0);
}

#[test]
fn nan_duplicate_and_out_of_order_samples_end_as_in_the_engine() {
    // the gate drops them itself while samples wait (as the engine would behind them)
    let model = fixture_model("tiny_vig");
    let s = turning(30, 6);
    let mut events = Vec::new();
    for (i, e) in s.events(0, true).into_iter().enumerate() {
        let dup = e.clone();
        let is_imu = matches!(e, Event::Imu { .. });
        events.push(e);
        if is_imu && i % 37 == 0 {
            events.push(dup); // same stamp again
        }
        if is_imu && i % 53 == 0 {
            if let Event::Imu { stamp_ns, accel, gyro } = &events[events.len() - 1] {
                let (stamp_ns, accel, gyro) = (*stamp_ns, *accel, *gyro);
                events.push(Event::Imu { stamp_ns: stamp_ns - 3_000_000, accel, gyro }); // older
                events.push(Event::Imu { stamp_ns: stamp_ns + 1_000_000, accel: [f64::NAN; 3], gyro }); // NaN
            }
        }
    }
    let (a, wa) = run_engine(&model, &events, EngineOptions::default());
    let (b, wb) = run_guarded(&model, &events, Limits::default());
    assert_same(&a, &b, "stale and NaN samples");
    for k in [WarningKind::ImuDuplicate, WarningKind::ImuOutOfOrder, WarningKind::ImuNonFinite] {
        assert!(count(&wa, k) > 0, "{k}");
        assert_eq!(count(&wa, k), count(&wb, k), "{k}");
    }
}
