//! Entry points of the cargo-fuzz targets (rust/dap-runtime/fuzz) and of the corpus replay
//! test (tests/input_fuzz_corpus.rs), so CI runs the saved inputs through exactly the code
//! the fuzzer ran. Each feeds arbitrary bytes to one reader the way the runtime uses it;
//! errors are the expected outcome, a panic or an unbounded allocation is a bug.
//!
//! At the top of the crate (it builds models from bytes as well as reading streams), so
//! nothing else uses it (docs/ARCHITECTURE.md, "Rust layers").

use std::path::Path;

use crate::input::{cdr, image, kitti_dir, mat, Event, ImageEncoding, McapSource, TopicOptions};
use crate::{DapPose, ModelConfig, Weights};

/// The fuzz targets, by name (the file names under fuzz/fuzz_targets and the corpus folders).
pub const TARGETS: [&str; 6] = ["weights", "config", "mcap", "cdr", "mat", "image"];

/// Runs target `name` on `data` (false for an unknown name).
pub fn run(name: &str, data: &[u8]) -> bool {
    match name {
        "weights" => weights(data),
        "config" => config(data),
        "mcap" => mcap(data),
        "cdr" => cdr(data),
        "mat" => mat(data),
        "image" => image(data),
        _ => return false,
    }
    true
}

/// A weights file: parse, check metadata, build the model from its config.
pub fn weights(data: &[u8]) {
    if let Ok(w) = Weights::from_bytes(data.to_vec()) {
        let _ = DapPose::from_weights(&w);
    }
}

/// A model config (the JSON of `__metadata__["config"]`).
pub fn config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = ModelConfig::from_json(text);
    }
}

/// A recording: open (summary or linear channel pass, topic selection), then every event
/// (the indexed reader when the file has a chunk index, the linear one when not).
pub fn mcap(data: &[u8]) {
    let Ok(src) = McapSource::from_bytes(Path::new("<fuzz>"), data, &TopicOptions::default()) else {
        return;
    };
    for ev in src.events() {
        if ev.is_err() {
            break;
        }
    }
}

/// A ROS 2 CDR payload through all four decoders.
pub fn cdr(data: &[u8]) {
    let _ = cdr::decode_image(data);
    let _ = cdr::decode_compressed_image(data);
    let _ = cdr::decode_imu(data);
    let _ = cdr::decode_nav_sat_fix(data);
}

/// A MATLAB v5 file (KITTI imus/XX.mat).
pub fn mat(data: &[u8]) {
    let _ = mat::list_variables(data);
    let _ = mat::read_matrix(data, kitti_dir::IMU_KEY);
}

/// An image: byte 0 picks the encoding (PNG, JPEG or a raw one, whose width, height and
/// step come from bytes 1..7), the rest is the data; decoded, then prepared at 24x40.
pub fn image(data: &[u8]) {
    let Some((&kind, rest)) = data.split_first() else { return };
    let encodings = [
        ImageEncoding::Png,
        ImageEncoding::Jpeg,
        ImageEncoding::Rgb8,
        ImageEncoding::Bgr8,
        ImageEncoding::Mono8,
        ImageEncoding::Rgba8,
        ImageEncoding::Bgra8,
    ];
    let encoding = encodings[kind as usize % encodings.len()];
    let (w, h, step, payload) = if encoding.is_compressed() {
        (0, 0, 0, rest)
    } else {
        if rest.len() < 6 {
            return;
        }
        let u = |i: usize| u32::from(u16::from_le_bytes([rest[i], rest[i + 1]]));
        (u(0), u(2), u(4), &rest[6..])
    };
    let event = Event::Image { stamp_ns: 0, width: w, height: h, encoding, step, data: payload.to_vec() };
    if let Some(Ok(img)) = image::decode_event(&event) {
        let _ = image::resize_area(&img, 24, 40);
    }
    let _ = image::prepare(encoding, w, h, step, payload, 24, 40);
}
