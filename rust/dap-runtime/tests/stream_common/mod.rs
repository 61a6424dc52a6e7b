//! Shared helpers of the stream_* tests: a synthetic sensor stream (frames, 100 Hz IMU,
//! GNSS, in the converter's stamp convention) and an offline reference that builds every
//! window the way `dap.data.windows.WindowDataset` does and runs `DapPose::forward` on it,
//! taking the first window's N poses and every later window's newest (python/dap/evaluate.py).
//! With `dta.context = "stream"` the DTA's scores run over the whole stream, as the
//! evaluator computes them: every pair's raw scores once, one stream context over all
//! pairs, and each window fused and decoded with those choices.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use dap_runtime::input::image::{self, RgbImage};
use dap_runtime::input::{Event, ImageEncoding, GNSS_STATUS_FIX, GNSS_STATUS_NO_FIX};
use dap_runtime::stream::gnss::{pair_feature, Mercator};
use dap_runtime::stream::{Engine, EngineOptions, FrameOutput, WarningKind};
use dap_runtime::model::config::DtaContext;
use dap_runtime::model::dta::{guard_valid, StreamContext};
use dap_runtime::model::motion_prior;
use dap_runtime::model::Window;
use dap_runtime::model::gnss_frame::GnssFrame;
use dap_runtime::{DapPose, Tensor};

pub const BASE: i64 = 1_600_000_000_000_000_000;
pub const R: usize = 10;

pub fn fixture_model(name: &str) -> DapPose {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../tests/fixtures/model_{name}.safetensors"));
    DapPose::load(&p).expect("fixture model")
}

pub fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dap_stream_{}_{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn hash(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^ (x >> 33)
}

/// How the IMU values evolve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Signal {
    /// Smooth sinusoids.
    Smooth,
    /// Linear in the sample index, so that interpolation across a gap is exact.
    Linear,
}

/// A synthetic sequence in the trainer's terms: frame times, true IMU samples (F-1)*R+1,
/// GNSS per frame (NaN rows = outages), rgb8 images.
#[derive(Clone, Debug)]
pub struct Synth {
    pub times_ns: Vec<i64>,
    pub imu: Vec<[f64; 6]>,
    pub lla: Vec<[f64; 3]>,
    pub images: Vec<RgbImage>,
}

impl Synth {
    pub fn new(frames: usize, h: usize, w: usize, seed: u64, jitter: bool, signal: Signal) -> Self {
        let times_ns: Vec<i64> = (0..frames)
            .map(|k| {
                let j = if jitter && k > 0 { (hash(seed ^ (k as u64 * 7919)) % 4_000_001) as i64 - 2_000_000 } else { 0 };
                k as i64 * 100_000_000 + j
            })
            .collect();
        let n = (frames - 1) * R + 1;
        let imu = (0..n)
            .map(|i| {
                let t = i as f64;
                match signal {
                    Signal::Smooth => [
                        0.3 * (0.05 * t + seed as f64).sin(),
                        0.2 * (0.031 * t).cos(),
                        9.81 + 0.1 * (0.07 * t).sin(),
                        0.01 * (0.02 * t).sin(),
                        0.02 * (0.043 * t + 1.0).sin(),
                        0.05 * (0.011 * t).cos(),
                    ],
                    Signal::Linear => [0.001 * t, -0.002 * t + 0.5, 9.81 + 0.0005 * t, 1e-4 * t, -2e-4 * t, 3e-4 * t + 0.01],
                }
            })
            .collect();
        let lla = (0..frames)
            .map(|k| {
                let s = k as f64 * 0.1;
                [49.0 + 7e-6 * s, 8.4 + 1.1e-5 * s, 110.0 + 0.05 * s]
            })
            .collect();
        let images = (0..frames)
            .map(|k| {
                let data = (0..h * w * 3).map(|i| (hash(seed * 1_000_003 + (k * h * w * 3 + i) as u64) >> 56) as u8).collect();
                RgbImage::new(w, h, data).expect("image")
            })
            .collect();
        Self { times_ns, imu, lla, images }
    }

    pub fn frames(&self) -> usize {
        self.times_ns.len()
    }

    pub fn outage(&mut self, frames: &[usize]) {
        for &k in frames {
            self.lla[k] = [f64::NAN; 3];
        }
    }

    /// Stamp (relative ns) of IMU sample n: t_k + (r (t_(k+1) - t_k)) / R.
    pub fn imu_stamp(&self, n: usize) -> i64 {
        let last = self.frames() - 1;
        let k = (n / R).min(last);
        let r = n - k * R;
        let k1 = (k + 1).min(last);
        let (a, b) = (self.times_ns[k] as f64, self.times_ns[k1] as f64);
        (a + (r as f64 * (b - a)) / R as f64).round() as i64
    }

    pub fn image_event(&self, k: usize) -> Event {
        let img = &self.images[k];
        Event::Image {
            stamp_ns: BASE + self.times_ns[k],
            width: img.width as u32,
            height: img.height as u32,
            encoding: ImageEncoding::Rgb8,
            step: 3 * img.width as u32,
            data: img.data.clone(),
        }
    }

    pub fn imu_event(&self, n: usize, delay: i64) -> Event {
        let v = self.imu[n];
        Event::Imu { stamp_ns: BASE + self.imu_stamp(n) + delay * 10_000_000, accel: [v[0], v[1], v[2]], gyro: [v[3], v[4], v[5]] }
    }

    pub fn gnss_event(&self, k: usize, offset_ns: i64) -> Event {
        let [lat, lon, alt] = self.lla[k];
        let status = if lat.is_nan() { GNSS_STATUS_NO_FIX } else { GNSS_STATUS_FIX };
        Event::Gnss { stamp_ns: BASE + self.times_ns[k] + offset_ns, lat, lon, alt, status, covariance: None }
    }

    /// All events in stamp order (ties IMU, GNSS, image), IMU delayed by `delay` samples.
    pub fn events(&self, delay: i64, with_gnss: bool) -> Vec<Event> {
        let mut ev: Vec<Event> = (0..self.imu.len()).map(|n| self.imu_event(n, delay)).collect();
        for k in 0..self.frames() {
            if with_gnss {
                ev.push(self.gnss_event(k, 0));
            }
            ev.push(self.image_event(k));
        }
        sort_events(&mut ev);
        ev
    }
}

pub fn sort_events(ev: &mut [Event]) {
    ev.sort_by_key(|e| (e.stamp_ns(), e.kind()));
}

/// The reference's view of the IMU stream: which stamped indices are missing (a large gap).
#[derive(Clone, Debug, Default)]
pub struct RefOptions {
    pub delay: i64,
    /// Stamped indices inside a large gap: candidates touching them are invalid.
    pub gap: Option<(i64, i64)>,
    /// GNSS input all zeros (no GNSS).
    pub no_gnss: bool,
}

/// Per emitted pair: relative pose and shifts (samples).
#[derive(Clone, Debug, Default)]
pub struct Reference {
    pub relative: Vec<[f32; 6]>,
    pub shift_v: Vec<Option<i64>>,
    pub shift_g: Vec<Option<i64>>,
    /// gap between the best and second-best valid dta_v similarity of each emitted pair
    pub margin_v: Vec<f32>,
}

/// Similarities closer than this are float-noise ties: the stream encodes each pair alone
/// and the window forward in one batch, so the features differ in the last bits (1e-7),
/// and a random-weight model's window-averaged similarities can tie that closely.
pub const TIE_MARGIN: f32 = 1e-5;

pub fn reference(model: &DapPose, s: &Synth, opts: &RefOptions) -> Reference {
    let c = &model.config;
    let (sl, n, (h, w)) = (c.seq_len, c.n_pairs(), (c.image_height, c.image_width));
    let (jmin, jn) = (c.offset_min, c.n_candidates());
    let l = (s.frames() - 1) * R + 1;
    let frames: Vec<Vec<f32>> =
        s.images.iter().map(|img| image::to_chw_f32(&image::resize_area(img, h, w).expect("resize"))).collect();
    // GNSS as dap.data.kitti.gnss_enu + windows._gnss_pairs
    let origin = s.lla.iter().find(|p| p[0].is_finite()).map(|p| Mercator::new(p[0], p[1], p[2]));
    let enu: Vec<Option<[f64; 3]>> = s
        .lla
        .iter()
        .map(|p| match origin {
            Some(m) if p[0].is_finite() && !opts.no_gnss => Some(m.enu(p[0], p[1], p[2])),
            _ => None,
        })
        .collect();
    let mut out = Reference::default();
    let mut stream = match model.dta_v.as_ref().map(|d| d.context) {
        Some(DtaContext::Stream { memory_pairs }) => Some(StreamContext::new(memory_pairs, jn)),
        _ => None,
    };
    // per pair of the sequence: (chosen candidate, margin of its stream scores)
    let mut chosen: Vec<(usize, f32)> = Vec::new();
    // prior translation "gnss_step": each pair's camera-frame GNSS step, from the stream's
    // orientation (the chosen candidates' gyro) and heading fit, started at identity
    let mut gnss_frame = GnssFrame::default();
    let mut gnss_cam: Vec<[f32; 3]> = Vec::new();
    for start in 0..=(s.frames() - sl) {
        let mut img = Vec::new();
        for f in &frames[start..start + sl] {
            img.extend_from_slice(f);
        }
        let images = Tensor::new(img, &[1, sl, 3, h, w]).expect("images");
        let mut imu = Vec::with_capacity(n * jn * (R + 1) * 6);
        let mut valid = Vec::with_capacity(n * jn);
        for k in 0..n {
            for i in 0..jn {
                let j = jmin + i as i64;
                let first = ((start + k) * R) as i64 + j;
                let t0 = first - opts.delay;
                let mut ok = t0 >= 0 && t0 + (R as i64) < l as i64;
                if let Some((a, b)) = opts.gap {
                    ok &= (first + R as i64) < a || first > b;
                }
                valid.push(ok);
                for r in 0..=R as i64 {
                    let idx = (t0 + r).clamp(0, l as i64 - 1) as usize;
                    // inside the gap the stream is interpolated linearly (exact for Signal::Linear)
                    imu.extend(s.imu[idx].iter().map(|&v| v as f32));
                }
            }
        }
        let imu = Tensor::new(imu, &[1, n, jn, R + 1, 6]).expect("imu");
        let mut g = Vec::with_capacity(n * 4);
        let mut fixes = Vec::with_capacity(n);
        for k in 0..n {
            let (f, fix) = pair_feature(enu[start + k], enu[start + k + 1]);
            g.extend_from_slice(&f);
            fixes.push(fix);
        }
        let gnss = Tensor::new(g, &[1, n, 4]).expect("gnss");
        // the pairs' frame intervals, as the engine takes them from the frame stamps
        let pair_dt: Vec<f32> =
            (0..n).map(|k| ((s.times_ns[start + k + 1] - s.times_ns[start + k]) as f64 * 1e-9) as f32).collect();
        // (with the "gnss_step" prior the poses are recomputed below from the stream's steps)
        let zeros = vec![0.0f32; n * 3];
        let mut o = model
            .forward_full(&images, &imu, model.has_gnss().then_some(&gnss), Some(&valid), Some(&pair_dt),
                model.config.needs_gnss_cam().then_some(zeros.as_slice()), None)
            .expect("forward");
        if let (Some(ctx), Some(dta_v)) = (stream.as_mut(), model.dta_v.as_ref()) {
            // the stream's choices: each new pair's raw scores join the stream's sums
            let rotvecs = model.dta_rotvecs(&imu, Some(&pair_dt)).expect("rotvecs");
            let (raw, _) = dta_v.similarity(&o.visual, &o.inertial, Some(&valid), rotvecs.as_deref()).expect("scores");
            for k in chosen.len().saturating_sub(start)..n {
                let flags = guard_valid(&valid[k * jn..(k + 1) * jn], jn);
                let scores = ctx.push(&raw.data()[k * jn..(k + 1) * jn], &flags).expect("context");
                let pick = dta_v.select(&Tensor::new(scores.clone(), &[1, 1, jn]).expect("t"), Some(&valid[k * jn..(k + 1) * jn])).expect("select")[0];
                let mut best: Vec<f32> = scores.iter().zip(&flags).filter(|(_, &ok)| ok).map(|(&v, _)| v).collect();
                best.sort_by(|a, b| b.total_cmp(a));
                chosen.push((pick, if best.len() > 1 { best[0] - best[1] } else { f32::INFINITY }));
            }
            let index: Vec<usize> = (0..n).map(|k| chosen[start + k].0).collect();
            let sel = model.select(&o.inertial, &imu, &index, None).expect("select");
            let l6 = (R + 1) * 6;
            for k in gnss_cam.len().saturating_sub(start)..n {
                let w = &sel.imu.data()[k * l6..(k + 1) * l6];
                let rot = motion_prior::integrate_gyro(w, pair_dt[k], &motion_prior::r_cam_imu()).expect("gyro");
                let rel = motion_prior::so3_exp(&motion_prior::so3_log(&rot));
                let row = &gnss.data()[k * 4..k * 4 + 4];
                gnss_cam.push(gnss_frame.step(&rel, [row[0] as f64, row[1] as f64, row[2] as f64], fixes[k]));
            }
            let cam: Vec<f32> = (0..n).flat_map(|k| gnss_cam[start + k]).collect();
            // gnss.frame "camera": the GNSS encoder reads the stream's steps (the forward
            // above read zeros), zeroed on pairs without a fix (DapPose::gnss_encoder_input)
            let cam_features = model.gnss_in_camera_frame().then(|| {
                model.encode_gnss(&model.gnss_encoder_input(&gnss, Some(&cam)).expect("encoder rows")).expect("gnss")
            });
            let window = Window {
                visual: &o.visual,
                gnss_features: cam_features.as_ref().or(o.gnss.as_ref()),
                align_v: &sel.align_v,
                align_g: &sel.align_v,
                imu: &sel.imu,
                gnss: model.has_gnss().then_some(&gnss),
                pair_dt: Some(&pair_dt),
                gnss_cam: model.config.needs_gnss_cam().then_some(cam.as_slice()),
                gnss_cam_log_var: None,
            };
            let bcf = model.fuse(&window).expect("fuse");
            o.pose = model.decode(&window, &bcf.fused).expect("decode");
            if let Some(d) = o.alignment.dta_v.as_mut() {
                d.shift = index;
            }
        }
        let from = if start == 0 { 0 } else { n - 1 };
        for k in from..n {
            let p = &o.pose.data()[k * 6..k * 6 + 6];
            out.relative.push([p[0], p[1], p[2], p[3], p[4], p[5]]);
            out.shift_v.push(o.shift_v().map(|a| jmin + a[k] as i64));
            out.shift_g.push(o.shift_g().map(|a| jmin + a[k] as i64));
            let margin = o.alignment.dta_v.as_ref().map_or(f32::INFINITY, |d| {
                let row = &d.sim.data()[k * jn..(k + 1) * jn];
                let mut best: Vec<f32> =
                    row.iter().zip(&valid[k * jn..(k + 1) * jn]).filter(|(_, &ok)| ok).map(|(&v, _)| v).collect();
                best.sort_by(|a, b| b.total_cmp(a));
                if best.len() > 1 { best[0] - best[1] } else { f32::INFINITY }
            });
            out.margin_v.push(if stream.is_some() { chosen[start + k].1 } else { margin });
        }
    }
    out
}

/// Run the engine over events; outputs and the engine's warning counts.
pub fn run_engine(model: &DapPose, events: &[Event], opts: EngineOptions) -> (Vec<FrameOutput>, std::collections::BTreeMap<WarningKind, u64>) {
    let mut e = Engine::new(model, opts);
    let mut out = Vec::new();
    for ev in events {
        out.extend(e.push(ev).expect("push"));
    }
    out.extend(e.finish().expect("finish"));
    (out, e.warning_counts().clone())
}

/// Stream outputs vs the reference: relative poses within `tol`, shifts equal.
pub fn assert_matches(out: &[FrameOutput], r: &Reference, tol: f32, what: &str) {
    assert_eq!(out.len(), r.relative.len() + 1, "{what}: frames out");
    assert_eq!(out[0].frame, 0);
    assert!(out[0].relative.is_none());
    let mut worst = 0f32;
    let mut ties = 0;
    for (i, f) in out[1..].iter().enumerate() {
        assert_eq!(f.frame, i + 1, "{what}: frame order");
        assert_eq!(f.shift_g, r.shift_g[i], "{what}: shift_g of pair {i}");
        if f.shift_v != r.shift_v[i] {
            // only a float-noise tie may flip, and then the pose follows the other candidate
            assert!(r.margin_v[i] < TIE_MARGIN, "{what}: shift_v of pair {i}: {:?} vs {:?} (margin {})", f.shift_v, r.shift_v[i], r.margin_v[i]);
            ties += 1;
            continue;
        }
        let rel = f.relative.expect("relative");
        for (a, b) in rel.iter().zip(&r.relative[i]) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(ties <= 2, "{what}: {ties} near-tied shift flips");
    assert!(worst <= tol, "{what}: relative poses differ by {worst}");
}

pub fn count(w: &std::collections::BTreeMap<WarningKind, u64>, k: WarningKind) -> u64 {
    w.get(&k).copied().unwrap_or(0)
}
