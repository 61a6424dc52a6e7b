//! Image decoding and INTER_AREA resize against OpenCV references
//! (tests/fixtures/streams/images.safetensors). Run with `-- --nocapture` for the figures.

mod input_common;

use dap_runtime::input::image::{self, resize_area_u8, RgbImage};
use dap_runtime::input::ImageEncoding;
use input_common::{compare, fixture, fnv1a64, source_pixels};
use safetensors::SafeTensors;
use serde_json::Value;

fn load() -> (Vec<u8>, Value, Value, usize) {
    let bytes = std::fs::read(fixture("images.safetensors")).expect("images fixture");
    let (_, meta) = SafeTensors::read_metadata(&bytes).expect("metadata");
    let m = meta.metadata().clone().expect("__metadata__");
    let resize: Value = serde_json::from_str(&m["resize"]).expect("resize json");
    let decode: Value = serde_json::from_str(&m["decode"]).expect("decode json");
    let jpeg: usize = m["jpeg_frames"].parse().expect("jpeg_frames");
    (bytes, resize, decode, jpeg)
}

fn dims(v: &Value) -> Vec<usize> {
    v.as_array().expect("array").iter().map(|x| x.as_u64().expect("int") as usize).collect()
}

#[test]
fn resize_matches_opencv_inter_area() {
    let (bytes, cases, _, _) = load();
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let cases = cases.as_array().expect("cases");
    assert!(cases.len() >= 10);
    let (mut total, mut equal, mut worst) = (0usize, 0usize, 0u8);
    for case in cases {
        let name = case["name"].as_str().expect("name");
        let src = dims(&case["src"]);
        let dst = dims(&case["dst"]);
        let (sh, sw, cn, dh, dw) = (src[0], src[1], src[2], dst[0], dst[1]);
        let seed = case["seed"].as_u64().expect("seed") as u32;
        let input = source_pixels(sh, sw, cn, seed);
        let t0 = std::time::Instant::now();
        let out = resize_area_u8(&input, sh, sw, cn, dh, dw).expect("resize");
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let reference = st.tensor(&format!("resize.{name}")).expect("tensor");
        let got: Vec<u8> = if case["stored"] == "full" {
            out.clone()
        } else {
            // every 32nd output row
            let row = dw * cn;
            (0..dh).step_by(32).flat_map(|y| out[y * row..(y + 1) * row].to_vec()).collect()
        };
        let (max, share) = compare(&got, reference.data());
        let hash = format!("{:016x}", fnv1a64(&out));
        println!(
            "{name:>20}: {sh}x{sw}x{cn} -> {dh}x{dw}: max abs diff {max}, {:.4} % equal, whole-output hash {} ({ms:.2} ms)",
            share * 100.0,
            if hash == case["fnv1a64"].as_str().unwrap_or("") { "equal" } else { "DIFFERS" }
        );
        assert!(max <= 1, "{name}: max abs diff {max}");
        assert_eq!(hash, case["fnv1a64"].as_str().expect("hash"), "{name}: output differs from OpenCV");
        total += got.len();
        equal += (share * got.len() as f64).round() as usize;
        worst = worst.max(max);
    }
    println!("all cases: max abs diff {worst}, {equal} of {total} bytes equal");
}

#[test]
fn png_decoding_matches_opencv_imread_color() {
    let (bytes, _, names, _) = load();
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    for name in names.as_array().expect("names") {
        let name = name.as_str().expect("name");
        let file = st.tensor(&format!("decode.{name}.file")).expect("file");
        let reference = st.tensor(&format!("decode.{name}")).expect("reference");
        let img = image::decode(ImageEncoding::Png, 0, 0, 0, file.data()).expect(name);
        assert_eq!(reference.shape(), &[img.height, img.width, 3], "{name}");
        let (max, share) = compare(&img.data, reference.data());
        println!("{name:>12}: {}x{}: max abs diff {max}, {:.1} % equal", img.height, img.width, share * 100.0);
        assert_eq!(max, 0, "{name}");
    }
}

#[test]
fn jpeg_decoding_close_to_opencv() {
    let (bytes, _, _, frames) = load();
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let path = fixture("seq00_jpeg_none.mcap");
    let src = dap_runtime::input::McapSource::open(&path, &Default::default()).expect("open");
    let mut k = 0;
    let (mut worst, mut eq, mut total) = (0u8, 0.0, 0usize);
    for ev in src.events() {
        let ev = ev.expect("event");
        let Some(img) = image::decode_event(&ev) else { continue };
        let img = img.expect("jpeg decodes");
        let reference = st.tensor(&format!("jpeg.frame{k}")).expect("reference");
        assert_eq!(reference.shape(), &[img.height, img.width, 3]);
        let (max, share) = compare(&img.data, reference.data());
        worst = worst.max(max);
        eq += share * img.data.len() as f64;
        total += img.data.len();
        k += 1;
    }
    assert_eq!(k, frames);
    println!("jpeg (jpeg-decoder vs libjpeg-turbo via cv2): max abs diff {worst}, {:.2} % equal", 100.0 * eq / total as f64);
    // different IDCT / chroma upsampling rounding: small differences only
    assert!(worst <= 4, "max abs diff {worst}");
}

#[test]
fn prepare_decodes_and_resizes_like_load_image() {
    // decode a PNG of the kitti fixture and resize 16x32 -> 8x16 (2x2 blocks)
    let png = std::fs::read(fixture("kitti/sequences/00/image_2/000000.png")).expect("png");
    let full = image::decode(ImageEncoding::Png, 0, 0, 0, &png).expect("decode");
    assert_eq!((full.height, full.width), (16, 32));
    let small = image::prepare(ImageEncoding::Png, 0, 0, 0, &png, 8, 16).expect("prepare");
    let direct = resize_area_u8(&full.data, 16, 32, 3, 8, 16).expect("resize");
    assert_eq!(small.data, direct);
    let same = image::prepare(ImageEncoding::Png, 0, 0, 0, &png, 16, 32).expect("same size");
    assert_eq!(same, full);
    let err = image::prepare(ImageEncoding::Png, 0, 0, 0, &png, 32, 32).expect_err("upscale");
    assert!(err.to_string().contains("upscaling"), "{err}");
    let t = image::to_chw_f32(&small);
    assert_eq!(t.len(), 3 * 8 * 16);
    assert_eq!(t[0], f32::from(small.data[0]) / 255.0);
    assert_eq!(t[8 * 16], f32::from(small.data[1]) / 255.0);
    let _ = RgbImage::new(1, 1, vec![1, 2, 3]).expect("rgb");
}
