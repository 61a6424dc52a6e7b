//! The stream engine against an offline reference (every window built as
//! dap.data.windows does, DapPose::forward, first window's N poses then each window's newest)
//! on synthetic streams: delays, jittered frame clocks, the model variants, and each
//! degradation (IMU gaps, duplicates, out-of-order and NaN samples, out-of-order and
//! undecodable frames, GNSS outages, interpolation and absence, image sizes, IMU stalls),
//! plus robust offset mode, look-ahead modes and bounded buffers.

mod stream_common;

use dap_runtime::input::{Event, ImageEncoding};
use dap_runtime::stream::{Engine, EngineOptions, Lookahead, OffsetMode, StreamError, WarningKind};
use stream_common::*;

const TOL: f32 = 1e-5;

#[test]
fn parity_with_offline_windows_and_delays() {
    let model = fixture_model("tiny_vig"); // 20x36, S = 6, shifts -7..5
    let mut s = Synth::new(24, 20, 36, 1, false, Signal::Smooth);
    s.outage(&[3, 4, 15]);
    for delay in [0, 3, -4, 5, -7] {
        let (out, warns) = run_engine(&model, &s.events(delay, true), EngineOptions::default());
        let r = reference(&model, &s, &RefOptions { delay, ..Default::default() });
        assert_matches(&out, &r, TOL, &format!("delay {delay}"));
        assert!(warns.values().all(|&n| n == 0), "delay {delay}: {warns:?}");
        // GNSS outages at frames 3, 4, 15 -> pairs 2, 3, 4 (frame = pair + 1), 14, 15
        let no_gnss: Vec<usize> = out.iter().filter(|f| f.frame > 0 && !f.gnss_valid).map(|f| f.frame).collect();
        assert_eq!(no_gnss, vec![3, 4, 5, 15, 16]);
        // absolute poses compose the relative ones from identity
        let composed = out.iter().skip(1).fold(nalgebra::Isometry3::identity(), |acc, f| {
            acc * dap_runtime::pose::pose_from_output(&f.relative.expect("rel"))
        });
        assert!((composed.translation.vector - out[out.len() - 1].pose.translation.vector).norm() < 1e-9);
    }
}

#[test]
fn rotation_dta_with_the_stream_context() {
    // tiny_rot: one rotation-scored DTA (no dta_g), scores carried over the whole stream
    // with a 3-pair memory: the engine's choices and poses equal the evaluator's protocol.
    let model = fixture_model("tiny_rot"); // 16x28, S = 8, shifts -6..9
    assert!(model.rotation_dta() && model.dta_g.is_none());
    let s = Synth::new(26, 16, 28, 4, true, Signal::Smooth);
    for delay in [0, 4, -5] {
        let (out, warns) = run_engine(&model, &s.events(delay, true), EngineOptions::default());
        let r = reference(&model, &s, &RefOptions { delay, ..Default::default() });
        assert_matches(&out, &r, TOL, &format!("tiny_rot delay {delay}"));
        assert!(warns.values().all(|&n| n == 0), "delay {delay}: {warns:?}");
        assert!(out[1..].iter().all(|f| f.shift_v.is_some() && f.shift_g.is_none()));
    }
}

#[test]
fn camera_frame_gnss_encoder() {
    // tiny_fuse: gnss.frame "camera" with the translation residual on. The engine's GNSS
    // encoder reads each cached pair's camera-frame step (zeros on pairs without a fix,
    // where the prior holds the last step) and equals the evaluator's protocol.
    // The fixture's weights with prior.residual_form "direct": the differenced corrections
    // a stream carries from window to window are not what this test is about (the window
    // reference decodes each window alone).
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/model_tiny_fuse.safetensors");
    let weights = dap_runtime::Weights::open(&path).expect("weights");
    let text = weights.metadata().and_then(|m| m.get("config")).expect("config");
    let mut cfg: serde_json::Value = serde_json::from_str(text).expect("config json");
    cfg["prior"]["residual_form"] = serde_json::json!("direct");
    let cfg = dap_runtime::model::config::ModelConfig::from_json(&cfg.to_string()).expect("config");
    let model = dap_runtime::DapPose::from_weights_with_config(&weights, cfg).expect("model"); // 8x16, S = 5, shifts -2..3
    assert!(model.gnss_in_camera_frame() && model.rotation_dta() && model.dta_g.is_none());
    let mut s = Synth::new(24, 8, 16, 5, false, Signal::Smooth);
    s.outage(&[6, 7, 15]);
    for delay in [0, 2, -2] {
        let (out, warns) = run_engine(&model, &s.events(delay, true), EngineOptions::default());
        let r = reference(&model, &s, &RefOptions { delay, ..Default::default() });
        assert_matches(&out, &r, TOL, &format!("tiny_fuse delay {delay}"));
        assert!(warns.values().all(|&n| n == 0), "delay {delay}: {warns:?}");
        // outages at frames 6, 7, 15 -> pairs without a fix end at frames 6, 7, 8, 15, 16
        let no_gnss: Vec<usize> = out.iter().filter(|f| f.frame > 0 && !f.gnss_valid).map(|f| f.frame).collect();
        assert_eq!(no_gnss, vec![6, 7, 8, 15, 16]);
    }
}

#[test]
fn eskf_camera_steps() {
    // prior.camera_step "eskf": the engine holds an EskfFrame fed the chosen candidate's IMU
    // window and each frame's fix with its stated variances. Until its filter starts
    // (START_MIN_PAIRS pairs and a fix 50 m from the first) the steps are GnssFrame's on
    // FixSmoother's fixes: the "gnss" source's raw step on the stream's first pair (the
    // smoother has no change yet, and the decoder is causal, so frame 1 is bit for bit the
    // same), smoothed ones after it; then they are the filter's. tests/test_ins.py checks
    // the steps themselves against python, stream_evaluator.rs the outputs.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/model_tiny_fuse.safetensors");
    let weights = dap_runtime::Weights::open(&path).expect("weights");
    let text = weights.metadata().and_then(|m| m.get("config")).expect("config");
    let model = |source: &str| {
        let mut cfg: serde_json::Value = serde_json::from_str(text).expect("config json");
        cfg["prior"]["camera_step"] = serde_json::json!(source);
        let cfg = dap_runtime::model::config::ModelConfig::from_json(&cfg.to_string()).expect("config");
        dap_runtime::DapPose::from_weights_with_config(&weights, cfg).expect("model") // 8x16, S = 5
    };
    let (gnss_model, eskf_model) = (model("gnss"), model("eskf"));
    // 25 m/s north: 50 m from the first fix after 20 pairs, so the filter starts at pair 29
    // (START_MIN_PAIRS) and steps from pair 30 on, which frame 31 is the first to emit
    let mut s = Synth::new(60, 8, 16, 5, false, Signal::Smooth);
    for (k, p) in s.lla.iter_mut().enumerate() {
        *p = [49.0 + 2.25e-4 * (k as f64 * 0.1), 8.4, 110.0];
    }
    let mut events = s.events(0, true);
    for (i, ev) in events.iter_mut().enumerate() {
        if let Event::Gnss { covariance, .. } = ev {
            // every other fix states its accuracy
            *covariance = (i % 2 == 0).then(|| dap_runtime::input::GnssCovariance::diagonal(0.5, 1.0));
        }
    }
    let run = |model: &dap_runtime::DapPose| {
        let mut e = Engine::new(model, EngineOptions::default());
        let mut out = Vec::new();
        for ev in &events {
            out.extend(e.push(ev).expect("push"));
        }
        out.extend(e.finish().expect("finish"));
        (out, e.stats().eskf_restarts)
    };
    let (g, g_restarts) = run(&gnss_model);
    let (e, e_restarts) = run(&eskf_model);
    assert_eq!((g.len(), e.len()), (60, 60));
    assert_eq!((g_restarts, e_restarts), (0, 0));
    for f in 0..2 {
        assert_eq!(g[f].relative, e[f].relative, "frame {f}: the first pair's step is the raw one");
    }
    assert!((2..31).all(|f| g[f].relative != e[f].relative), "the smoothed fixes changed nothing");
    assert!((31..60).all(|f| g[f].relative != e[f].relative), "the filter's steps changed nothing");
    assert!(e.iter().all(|f| f.relative.is_none_or(|r| r.iter().all(|x| x.is_finite()))));
}

#[test]
fn jittered_frames_exact_lookahead() {
    // KITTI's camera is not exactly 10 Hz: the grid follows the frame stamps, and the exact
    // look-ahead waits for the frames that fix it, so the stream equals the windows.
    let model = fixture_model("tiny_vig");
    let s = Synth::new(20, 20, 36, 2, true, Signal::Smooth);
    let events = s.events(0, true);
    let r = reference(&model, &s, &RefOptions::default());
    let (out, _) = run_engine(&model, &events, EngineOptions::default());
    assert_matches(&out, &r, TOL, "jittered, exact");
    // extrapolating the grid past the newest frame is only approximate on such a clock
    let opts = EngineOptions { lookahead: Lookahead::Extrapolate, ..Default::default() };
    let (approx, _) = run_engine(&model, &events, opts);
    assert_eq!(approx.len(), out.len());
    assert!(approx.iter().zip(&out).any(|(a, b)| a.relative != b.relative), "extrapolation changed nothing");
    // on uniform frames the extrapolating look-ahead gives the same numbers
    let u = Synth::new(20, 20, 36, 2, false, Signal::Smooth);
    let opts = EngineOptions { lookahead: Lookahead::Extrapolate, ..Default::default() };
    let (out, _) = run_engine(&model, &u.events(2, true), opts);
    assert_matches(&out, &reference(&model, &u, &RefOptions { delay: 2, ..Default::default() }), TOL, "uniform, extrapolate");
}

#[test]
fn variants_vi_and_no_dta() {
    for (name, h, w) in [("tiny_vi", 16, 32), ("tiny_nodta", 16, 24)] {
        let model = fixture_model(name);
        let s = Synth::new(22, h, w, 3, false, Signal::Smooth);
        for delay in [0, 2] {
            let (out, _) = run_engine(&model, &s.events(delay, true), EngineOptions::default());
            let r = reference(&model, &s, &RefOptions { delay, ..Default::default() });
            assert_matches(&out, &r, TOL, &format!("{name} delay {delay}"));
            if name == "tiny_nodta" {
                assert!(out.iter().all(|f| f.shift_v.is_none() && f.shift_g.is_none()));
            } else {
                assert!(out[1..].iter().all(|f| f.shift_v.is_some() && f.shift_g.is_none()));
            }
        }
    }
}

#[test]
fn emission_order_and_latency_bound() {
    // First window at frame S-1 gives frames 0..S-1 at once, then one pose per frame, each
    // as soon as the IMU look-ahead (offset_max = 5 samples) and the frame fixing its grid
    // (ceil(5 / 10) = 1 frame later) are in.
    let model = fixture_model("tiny_vig");
    let s = Synth::new(12, 20, 36, 4, false, Signal::Smooth);
    let mut e = Engine::new(&model, EngineOptions::default());
    let mut emitted_at: Vec<(usize, i64)> = Vec::new(); // (frame, stamp of the event that released it)
    for ev in s.events(0, true) {
        for f in e.push(&ev).expect("push") {
            emitted_at.push((f.frame, ev.stamp_ns() - BASE));
        }
    }
    let tail: Vec<usize> = e.finish().expect("finish").iter().map(|f| f.frame).collect();
    let first: Vec<usize> = emitted_at.iter().filter(|(_, t)| *t == emitted_at[0].1).map(|(f, _)| *f).collect();
    assert_eq!(first, vec![0, 1, 2, 3, 4, 5]);
    // frame f (f >= 5) needs IMU up to t_f + 50 ms, grid-final once frame f+1 arrives
    for &(f, t) in &emitted_at {
        if f >= 5 {
            assert_eq!(t, (f as i64 + 1) * 100_000_000, "frame {f} released at {t}");
        }
    }
    // the last frame is released by the end of the stream
    assert_eq!(tail, vec![11]);
    assert_eq!(e.push(&s.image_event(0)).err().map(|e| matches!(e, StreamError::Finished)), Some(true));
}

fn linear_synth() -> Synth {
    Synth::new(24, 20, 36, 5, false, Signal::Linear)
}

#[test]
fn imu_small_gap_nan_duplicates_out_of_order_are_absorbed() {
    let model = fixture_model("tiny_vig");
    let s = linear_synth();
    let clean = s.events(0, true);
    let r = reference(&model, &s, &RefOptions::default());
    let (base, _) = run_engine(&model, &clean, EngineOptions::default());
    assert_matches(&base, &r, TOL, "clean");

    let imu_at = |ev: &Event, n: usize| matches!(ev, Event::Imu { stamp_ns, .. } if *stamp_ns == BASE + s.imu_stamp(n));
    // a gap of 3 samples (interpolated: the signal is linear, so nothing changes)
    let gap: Vec<Event> = clean.iter().filter(|e| !(101..=103).any(|n| imu_at(e, n))).cloned().collect();
    let (out, w) = run_engine(&model, &gap, EngineOptions::default());
    assert_matches(&out, &r, TOL, "3-sample gap");
    assert_eq!(count(&w, WarningKind::ImuGapInterpolated), 1);
    assert_eq!(count(&w, WarningKind::ImuGap), 0);

    // a NaN sample: dropped, a one-sample gap
    let nan: Vec<Event> = clean
        .iter()
        .map(|e| match e {
            Event::Imu { stamp_ns, gyro, .. } if imu_at(e, 150) => Event::Imu { stamp_ns: *stamp_ns, accel: [f64::NAN, 0.0, 0.0], gyro: *gyro },
            other => other.clone(),
        })
        .collect();
    let (out, w) = run_engine(&model, &nan, EngineOptions::default());
    assert_matches(&out, &r, TOL, "NaN sample");
    assert_eq!((count(&w, WarningKind::ImuNonFinite), count(&w, WarningKind::ImuGapInterpolated)), (1, 1));

    // duplicated stamps (with other values) and a late sample: dropped
    let mut dup = Vec::new();
    for e in &clean {
        dup.push(e.clone());
        if imu_at(e, 60) || imu_at(e, 61) {
            if let Event::Imu { stamp_ns, .. } = e {
                dup.push(Event::Imu { stamp_ns: *stamp_ns, accel: [99.0; 3], gyro: [99.0; 3] });
            }
        }
        if imu_at(e, 80) {
            dup.push(s.imu_event(70, 0)); // 100 ms late
        }
    }
    let (out, w) = run_engine(&model, &dup, EngineOptions::default());
    assert_matches(&out, &r, TOL, "duplicates and late samples");
    assert_eq!((count(&w, WarningKind::ImuDuplicate), count(&w, WarningKind::ImuOutOfOrder)), (2, 1));
}

#[test]
fn imu_large_gap_masks_candidates() {
    let model = fixture_model("tiny_vig");
    let s = linear_synth();
    // stamped indices 83..=90 missing: 8 samples, more than the 5 that are interpolated
    let (a, b) = (83i64, 90i64);
    let events: Vec<Event> = s
        .events(0, true)
        .into_iter()
        .filter(|e| !matches!(e, Event::Imu { stamp_ns, .. } if (a..=b).any(|n| *stamp_ns == BASE + s.imu_stamp(n as usize))))
        .collect();
    let (out, w) = run_engine(&model, &events, EngineOptions::default());
    let r = reference(&model, &s, &RefOptions { gap: Some((a, b)), ..Default::default() });
    assert_matches(&out, &r, TOL, "8-sample gap");
    // (the mask matters: the reference without it differs)
    let unmasked = reference(&model, &s, &RefOptions::default());
    assert!(unmasked.relative.iter().zip(&r.relative).any(|(a, b)| a != b));
    assert_eq!(count(&w, WarningKind::ImuGap), 1, "one warning per gap: {w:?}");
    // pair 8 (frames 8, 9) spans stamped indices 73..=95: every candidate touches the gap
    let f9 = &out[9];
    assert_eq!(f9.valid_candidates, 0);
    assert!(count(&w, WarningKind::NoValidCandidate) >= 1);
    assert!(f9.relative.expect("pose").iter().all(|v| v.is_finite()));
    // pair 7 keeps the candidates that end before the gap
    assert!(out[8].valid_candidates > 0 && out[8].valid_candidates < 13);
}

#[test]
fn imu_stall_times_out_and_keeps_going() {
    let model = fixture_model("tiny_vig");
    let s = Synth::new(40, 20, 36, 6, false, Signal::Smooth);
    // the IMU stops after 1.2 s; frames go on for 2.7 s more
    let events: Vec<Event> =
        s.events(0, true).into_iter().filter(|e| !matches!(e, Event::Imu { stamp_ns, .. } if *stamp_ns > BASE + 1_200_000_000)).collect();
    let mut e = Engine::new(&model, EngineOptions::default());
    let mut out = Vec::new();
    let mut max_pending = 0;
    for ev in &events {
        out.extend(e.push(ev).expect("push"));
        max_pending = max_pending.max(e.buffer_lens().pending_frames);
    }
    out.extend(e.finish().expect("finish"));
    assert_eq!(out.len(), 40);
    assert!(max_pending <= 13, "pending frames bounded by the 1 s timeout: {max_pending}");
    assert!(e.stats().forced_completions > 10);
    assert!(e.warning_counts().get(&WarningKind::ImuLate).copied().unwrap_or(0) > 10);
    assert!(out.iter().all(|f| f.pose.translation.vector.iter().all(|v| v.is_finite())));
}

#[test]
fn frames_out_of_order_and_undecodable_are_dropped() {
    let model = fixture_model("tiny_vig");
    let s = Synth::new(20, 20, 36, 7, false, Signal::Smooth);
    let clean = s.events(0, true);
    let (base, _) = run_engine(&model, &clean, EngineOptions::default());
    let mut bad = Vec::new();
    for e in &clean {
        bad.push(e.clone());
        if let Event::Image { stamp_ns, .. } = e {
            if *stamp_ns == BASE + s.times_ns[8] {
                bad.push(s.image_event(6)); // an old frame again
                bad.push(s.image_event(8)); // the same stamp again
            }
            if *stamp_ns == BASE + s.times_ns[12] {
                // garbage PNG a little later: dropped
                bad.push(Event::Image {
                    stamp_ns: stamp_ns + 1_000_000,
                    width: 0,
                    height: 0,
                    encoding: ImageEncoding::Png,
                    step: 0,
                    data: b"not a png".to_vec(),
                });
            }
        }
    }
    let mut e = Engine::new(&model, EngineOptions::default());
    let mut out = Vec::new();
    for ev in &bad {
        out.extend(e.push(ev).expect("push"));
    }
    out.extend(e.finish().expect("finish"));
    assert_eq!(out.len(), base.len());
    for (a, b) in out.iter().zip(&base) {
        assert_eq!(a.relative, b.relative);
        assert_eq!(a.frame, b.frame);
    }
    assert_eq!(e.warning_counts().get(&WarningKind::FrameOutOfOrder), Some(&2));
    assert_eq!(e.warning_counts().get(&WarningKind::FrameUndecodable), Some(&1));
    assert_eq!(e.stats().frames_dropped, 3);
}

#[test]
fn image_sizes() {
    let model = fixture_model("tiny_vig"); // input 20x36
    // 2x larger frames are reduced with INTER_AREA, as the trainer's loader does
    let big = Synth::new(14, 40, 72, 8, false, Signal::Smooth);
    let (out, _) = run_engine(&model, &big.events(0, true), EngineOptions::default());
    assert_matches(&out, &reference(&model, &big, &RefOptions::default()), TOL, "2x frames");
    // a fractional factor too
    let odd = Synth::new(12, 31, 50, 9, false, Signal::Smooth);
    let (out, _) = run_engine(&model, &odd.events(0, true), EngineOptions::default());
    assert_matches(&out, &reference(&model, &odd, &RefOptions::default()), TOL, "31x50 frames");
    // smaller than the model input: an error naming both sizes
    let small = Synth::new(3, 16, 36, 9, false, Signal::Smooth);
    let mut e = Engine::new(&model, EngineOptions::default());
    let err = small.events(0, true).iter().find_map(|ev| e.push(ev).err()).expect("an error");
    let msg = err.to_string();
    assert!(matches!(err, StreamError::Image { .. }), "{msg}");
    assert!(msg.contains("16x36") && msg.contains("20x36"), "{msg}");
}

#[test]
fn gnss_interpolated_absent_and_out_of_order() {
    let model = fixture_model("tiny_vig");
    let s = Synth::new(20, 20, 36, 10, false, Signal::Smooth);
    let r = reference(&model, &s, &RefOptions::default());
    // fixes half a frame off the camera stamps (10 Hz, at t_k - 50 ms, each at the position
    // the motion has there): positions at the camera stamps are interpolated
    let mut shifted: Vec<Event> = s.events(0, false);
    let p = |k: i64| -> [f64; 3] {
        let last = s.frames() as i64 - 1;
        let (a, b) = if k < 0 { (0, 1) } else if k > last { (last - 1, last) } else { (k, k) };
        let (pa, pb) = (s.lla[a as usize], s.lla[b as usize]);
        let w = if a == b { 0.0 } else { (k - a) as f64 };
        [0, 1, 2].map(|c| pa[c] + (pb[c] - pa[c]) * w)
    };
    for k in 0..=s.frames() as i64 {
        let (a, b) = (p(k - 1), p(k));
        let stamp = BASE + k * 100_000_000 - 50_000_000;
        let [lat, lon, alt] = [0, 1, 2].map(|c| 0.5 * (a[c] + b[c]));
        shifted.push(Event::Gnss { stamp_ns: stamp, lat, lon, alt, status: dap_runtime::input::GNSS_STATUS_FIX, covariance: None });
    }
    sort_events(&mut shifted);
    let (out, _) = run_engine(&model, &shifted, EngineOptions::default());
    let mut worst = 0f32;
    for (f, rr) in out[1..].iter().zip(&r.relative) {
        for (a, b) in f.relative.expect("rel").iter().zip(rr) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(worst < 1e-4, "interpolated GNSS: {worst}");
    assert!(out[1..].iter().all(|f| f.gnss_valid));

    // no GNSS at all (a VIG model with --allow-no-gnss): zeros, as the trainer without gnss/
    let (out, _) = run_engine(&model, &s.events(0, false), EngineOptions::default());
    let r0 = reference(&model, &s, &RefOptions { no_gnss: true, ..Default::default() });
    assert_matches(&out, &r0, TOL, "no GNSS");
    assert!(out.iter().all(|f| !f.gnss_valid));

    // a late and a repeated fix are dropped
    let mut ev = s.events(0, true);
    ev.insert(ev.len() / 2, s.gnss_event(2, 0));
    let dup_at = ev.iter().position(|e| matches!(e, Event::Gnss { stamp_ns, .. } if *stamp_ns == BASE + s.times_ns[15])).expect("fix");
    ev.insert(dup_at + 1, s.gnss_event(15, 0));
    let (out, w) = run_engine(&model, &ev, EngineOptions::default());
    assert_matches(&out, &r, TOL, "late GNSS");
    assert_eq!((count(&w, WarningKind::GnssOutOfOrder), count(&w, WarningKind::GnssDuplicate)), (1, 1));
}

#[test]
fn robust_offset_mode() {
    let model = fixture_model("tiny_vig");
    let s = Synth::new(40, 20, 36, 11, false, Signal::Smooth);
    let events = s.events(2, true);
    let window = 7;
    let (arg, _) = run_engine(&model, &events, EngineOptions { offset_window: window, ..Default::default() });
    let opts = EngineOptions { offset_mode: OffsetMode::Robust, offset_window: window, ..Default::default() };
    let (rob, _) = run_engine(&model, &events, opts);
    assert_eq!(arg.len(), rob.len());
    // argmax mode: the selected candidate is the argmax; robust: nearest to the median
    let mut hist: Vec<i64> = Vec::new();
    for (a, r) in arg[1..].iter().zip(&rob[1..]) {
        assert_eq!(a.selected_v, a.shift_v);
        assert_eq!(r.shift_v, a.shift_v, "dta_v's argmax is per pair, the same in both modes");
        hist.push(r.shift_v.expect("shift"));
        let tail = &hist[hist.len().saturating_sub(window)..];
        let mut v = tail.to_vec();
        v.sort_unstable();
        let med = if v.len() % 2 == 1 { v[v.len() / 2] as f64 } else { (v[v.len() / 2 - 1] + v[v.len() / 2]) as f64 / 2.0 };
        assert_eq!(r.robust_v, Some(med));
        let sel = r.selected_v.expect("selected") as f64;
        assert!((sel - med).abs() <= 0.5 || r.valid_candidates < 13, "selected {sel} for median {med}");
        assert!(r.robust_g.is_some());
    }
    // argmax mode's robust values are the same running medians (reported, not applied)
    assert_eq!(arg.last().map(|f| f.robust_v), rob.last().map(|f| f.robust_v));
}

#[test]
fn buffers_stay_bounded_on_a_long_stream() {
    // 3 minutes at 10 Hz (1800 frames, 18000 IMU samples), built on the fly
    let model = fixture_model("tiny_vig");
    let frames = 1800usize;
    let s = Synth::new(2, 20, 36, 12, false, Signal::Smooth); // one image pair reused
    let mut e = Engine::new(&model, EngineOptions::default());
    let mut outs = 0usize;
    let mut peak = dap_runtime::stream::BufferLens::default();
    for k in 0..frames {
        let t = k as i64 * 100_000_000;
        let mut ev = Vec::new();
        if k > 0 {
            for r in 1..=R as i64 {
                let n = (k as i64 - 1) * R as i64 + r;
                let v = 0.01 * n as f64;
                ev.push(Event::Imu { stamp_ns: BASE + n * 10_000_000, accel: [v.sin(), v.cos(), 9.81], gyro: [0.0, 0.0, v.sin() * 0.1] });
            }
        } else {
            ev.push(Event::Imu { stamp_ns: BASE, accel: [0.0, 1.0, 9.81], gyro: [0.0; 3] });
        }
        let dap_runtime::input::Event::Gnss { lat, lon, alt, status, covariance, .. } = s.gnss_event(0, 0) else { unreachable!() };
        ev.push(Event::Gnss { stamp_ns: BASE + t, lat: lat + 1e-6 * k as f64, lon, alt, status, covariance });
        let Event::Image { width, height, encoding, step, data, .. } = s.image_event(k % 2) else { unreachable!() };
        ev.push(Event::Image { stamp_ns: BASE + t, width, height, encoding, step, data });
        for x in &ev {
            outs += e.push(x).expect("push").len();
            let b = e.buffer_lens();
            peak = dap_runtime::stream::BufferLens {
                imu: peak.imu.max(b.imu),
                gnss: peak.gnss.max(b.gnss),
                pending_frames: peak.pending_frames.max(b.pending_frames),
                pairs: peak.pairs.max(b.pairs),
                grid_frames: peak.grid_frames.max(b.grid_frames),
                offset_window: peak.offset_window.max(b.offset_window),
            };
        }
    }
    outs += e.finish().expect("finish").len();
    assert_eq!(outs, frames);
    // IMU: from the next pair's most negative candidate (7 samples before its frame) to
    // the newest sample, ~1-2 frames ahead
    assert!(peak.imu <= 40, "{peak:?}");
    assert!(peak.gnss <= 4 && peak.pending_frames <= 2 && peak.pairs <= 5 && peak.grid_frames <= 5, "{peak:?}");
    assert!(peak.offset_window <= 50);
    assert_eq!(e.stats().peak, peak);
}
