//! Memory of the stream engine over a long synthetic stream (docs/STREAMS.md, "Memory").
//!
//!     cargo run --release -p dap-runtime --example stream_memory -- MODEL.safetensors MINUTES
//!
//! Feeds MINUTES of an in-process synthetic stream (camera 10 Hz raw rgb8 at the model's
//! input size, IMU 100 Hz, GNSS 10 Hz) through `stream::Engine` and prints the peak RSS
//! (VmHWM) and the peak buffer lengths; compare 1 and 60 minutes: equal peaks mean nothing
//! grows with the stream's length.

use dap_runtime::input::{Event, ImageEncoding, GNSS_STATUS_FIX};
use dap_runtime::stream::{Engine, EngineOptions};
use dap_runtime::DapPose;

const BASE: i64 = 1_600_000_000_000_000_000;

fn status_kib(key: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        eprintln!("usage: stream_memory MODEL.safetensors MINUTES");
        std::process::exit(2);
    }
    let model = match DapPose::load(&args[1]) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let minutes: f64 = args[2].parse().unwrap_or(1.0);
    let frames = (minutes * 600.0).round() as usize;
    let (h, w) = (model.config.image_height, model.config.image_width);
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let images: Vec<Vec<u8>> = (0..16)
        .map(|_| {
            (0..h * w * 3)
                .map(|_| {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    (seed >> 56) as u8
                })
                .collect()
        })
        .collect();
    let rss_start = status_kib("VmRSS:").unwrap_or(0);
    let mut engine = Engine::new(&model, EngineOptions::default());
    let start = std::time::Instant::now();
    let mut poses = 0usize;
    let mut checkpoints = Vec::new();
    for k in 0..frames {
        let t = BASE + k as i64 * 100_000_000;
        let first = if k == 0 { 0 } else { (k - 1) * 10 + 1 };
        for n in first..=k * 10 {
            let x = n as f64 * 0.01;
            let ev = Event::Imu {
                stamp_ns: BASE + n as i64 * 10_000_000,
                accel: [0.3 * x.sin(), 0.2 * (0.7 * x).cos(), 9.81],
                gyro: [0.0, 0.01 * x.cos(), 0.05 * (0.3 * x).sin()],
            };
            poses += engine.push(&ev).map(|o| o.len()).unwrap_or(0);
        }
        let s = k as f64 * 0.1;
        let fix = Event::Gnss { stamp_ns: t, lat: 49.0 + 7e-5 * s, lon: 8.4 + 1e-4 * s, alt: 110.0, status: GNSS_STATUS_FIX, covariance: None };
        poses += engine.push(&fix).map(|o| o.len()).unwrap_or(0);
        let img = Event::Image {
            stamp_ns: t,
            width: w as u32,
            height: h as u32,
            encoding: ImageEncoding::Rgb8,
            step: 3 * w as u32,
            data: images[k % images.len()].clone(),
        };
        match engine.push(&img) {
            Ok(o) => poses += o.len(),
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
        }
        if (k + 1) % 6000 == 0 || k + 1 == frames {
            checkpoints.push(((k + 1) as f64 / 600.0, status_kib("VmHWM:").unwrap_or(0), status_kib("VmRSS:").unwrap_or(0)));
        }
    }
    poses += engine.finish().map(|o| o.len()).unwrap_or(0);
    let peak = engine.stats().peak;
    println!(
        "model {} {}x{}: {minutes} min = {frames} frames, {poses} poses in {:.1} s ({:.2} ms/frame)",
        model.config.name,
        h,
        w,
        start.elapsed().as_secs_f64(),
        start.elapsed().as_secs_f64() * 1e3 / frames.max(1) as f64
    );
    println!("RSS before the stream {rss_start} KiB");
    for (m, hwm, rss) in checkpoints {
        println!("after {m:6.1} min: peak RSS (VmHWM) {hwm} KiB, RSS {rss} KiB");
    }
    println!(
        "peak buffers: IMU {} samples, GNSS {} fixes, pending {} frames, pairs {}, grid {} frames, offset window {}",
        peak.imu, peak.gnss, peak.pending_frames, peak.pairs, peak.grid_frames, peak.offset_window
    );
}
