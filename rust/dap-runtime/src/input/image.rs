//! Camera frames: decode to RGB, resize exactly like the trainer, convert to model input.
//!
//! The trainer (`dap.data.kitti.load_image`) reads an image with
//! `cv2.imdecode(..., IMREAD_COLOR)` (BGR, 8-bit: 16-bit PNGs keep their high byte, gray is
//! replicated to three channels, alpha is dropped), resizes it with
//! `cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)` when the stored size differs, turns
//! it to RGB, and `dap.data.windows` divides by 255 in float32. This module does the same:
//! [`decode`] -> [`resize_area`] -> [`to_chw_f32`]. Channel order does not matter to the
//! resize (each channel is resized on its own), so RGB here and BGR in OpenCV agree.
//!
//! [`resize_area`] re-implements OpenCV's CPU `INTER_AREA` for 8-bit images (imgproc
//! resize.cpp) operation for operation, so the bytes are identical, not just close:
//! - same size: a copy;
//! - both scale factors integers (`scale = 1 / (dst / src)` in f64 within `DBL_EPSILON` of
//!   an integer): the "area fast" path, block means; 2x2 blocks as `(a + b + c + d + 2) >> 2`,
//!   other blocks as `round_half_even(sum as f32 * (1 / area) as f32)`;
//! - otherwise (fractional factors, >= 1 on both axes): the area-weighted path with OpenCV's
//!   tables (`computeResizeAreaTab`: f64 cell bounds, weights rounded to f32, the 1e-3 edge
//!   tolerance), f32 accumulation in OpenCV's order (row sums, then weighted rows), rounded
//!   half to even and saturated.
//! - Upscaling on either axis (OpenCV then falls back to a bilinear variant) is rejected with
//!   [`ImageError::Upscale`]: the runtime never needs it for KITTI-sized input.

/// The decoders' error is defined in input/mod.rs (inside [`super::InputError`], which
/// this file's readers share); re-exported here, its old home.
pub use super::ImageError;
use super::{Event, ImageEncoding};

/// An 8-bit RGB image, row-major (height, width, 3).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, ImageError> {
        let need = width.checked_mul(height).and_then(|n| n.checked_mul(3));
        if need != Some(data.len()) {
            return Err(ImageError::Invalid(format!("{} bytes for a {width}x{height} RGB image", data.len())));
        }
        Ok(RgbImage { width, height, data })
    }

    /// The pixel (r, g, b) at row y, column x (None outside).
    pub fn pixel(&self, y: usize, x: usize) -> Option<[u8; 3]> {
        if y >= self.height || x >= self.width {
            return None;
        }
        let i = (y * self.width + x) * 3;
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }
}

/// Largest decoded image accepted (pixels), against corrupt headers claiming huge sizes.
pub const MAX_PIXELS: usize = 1 << 26;

/// Decode image bytes to RGB. Raw encodings need `width`, `height` and `step` (bytes per
/// row, at least width * channels; rows may be padded); PNG and JPEG carry their own size.
pub fn decode(encoding: ImageEncoding, width: u32, height: u32, step: u32, data: &[u8]) -> Result<RgbImage, ImageError> {
    match encoding {
        ImageEncoding::Png => decode_png(data),
        ImageEncoding::Jpeg => decode_jpeg(data),
        raw => decode_raw(raw, width as usize, height as usize, step as usize, data),
    }
}

/// Decode the image of an [`Event::Image`] (None for other events).
pub fn decode_event(event: &Event) -> Option<Result<RgbImage, ImageError>> {
    match event {
        Event::Image { width, height, encoding, step, data, .. } => Some(decode(*encoding, *width, *height, *step, data)),
        _ => None,
    }
}

fn decode_raw(encoding: ImageEncoding, width: usize, height: usize, step: usize, data: &[u8]) -> Result<RgbImage, ImageError> {
    let cn = encoding
        .raw_channels()
        .ok_or_else(|| ImageError::Invalid(format!("{encoding} is not a raw encoding")))?;
    if width == 0 || height == 0 {
        return Err(ImageError::Invalid(format!("empty {width}x{height} image")));
    }
    if width.saturating_mul(height) > MAX_PIXELS {
        return Err(ImageError::Invalid(format!("{width}x{height} exceeds {MAX_PIXELS} pixels")));
    }
    let row = width * cn;
    if step < row {
        return Err(ImageError::Invalid(format!("step {step} < width {width} x {cn} bytes for {encoding}")));
    }
    let need = step * (height - 1) + row;
    if data.len() < need {
        return Err(ImageError::Invalid(format!(
            "{} data bytes for {width}x{height} {encoding} with step {step} (needs {need})",
            data.len()
        )));
    }
    let mut out = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        let src = &data[y * step..y * step + row];
        match encoding {
            ImageEncoding::Rgb8 => out.extend_from_slice(src),
            ImageEncoding::Bgr8 => src.chunks_exact(3).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            ImageEncoding::Rgba8 => src.chunks_exact(4).for_each(|p| out.extend_from_slice(&p[..3])),
            ImageEncoding::Bgra8 => src.chunks_exact(4).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => src.iter().for_each(|&v| out.extend_from_slice(&[v, v, v])),
        }
    }
    RgbImage::new(width, height, out)
}

fn decode_png(data: &[u8]) -> Result<RgbImage, ImageError> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(data));
    // EXPAND: palette -> RGB(A), gray < 8 bit -> 8 bit (scaled), tRNS -> alpha;
    // STRIP_16: 16-bit samples keep their high byte (libpng's png_set_strip_16, as OpenCV)
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(|e| ImageError::Png(e.to_string()))?;
    let (w, h) = {
        let info = reader.info();
        (info.width as usize, info.height as usize)
    };
    if w.saturating_mul(h) > MAX_PIXELS {
        return Err(ImageError::Png(format!("{w}x{h} exceeds {MAX_PIXELS} pixels")));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ImageError::Png(format!("{w}x{h}: output size overflows")))?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(|e| ImageError::Png(e.to_string()))?;
    let (w, h, line) = (frame.width as usize, frame.height as usize, frame.line_size);
    let cn = match frame.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(ImageError::Png("palette left unexpanded".into())),
    };
    if frame.bit_depth != png::BitDepth::Eight || line < w * cn || buf.len() < line * h {
        return Err(ImageError::Png(format!("unexpected output {:?} {:?} line {line}", frame.color_type, frame.bit_depth)));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &buf[y * line..y * line + w * cn];
        match cn {
            1 => row.iter().for_each(|&v| out.extend_from_slice(&[v, v, v])),
            2 => row.chunks_exact(2).for_each(|p| out.extend_from_slice(&[p[0], p[0], p[0]])),
            3 => out.extend_from_slice(row),
            _ => row.chunks_exact(4).for_each(|p| out.extend_from_slice(&p[..3])),
        }
    }
    RgbImage::new(w, h, out)
}

fn decode_jpeg(data: &[u8]) -> Result<RgbImage, ImageError> {
    let mut decoder = jpeg_decoder::Decoder::new(std::io::Cursor::new(data));
    decoder.set_max_decoding_buffer_size(MAX_PIXELS * 4);
    let pixels = decoder.decode().map_err(|e| ImageError::Jpeg(e.to_string()))?;
    let info = decoder.info().ok_or_else(|| ImageError::Jpeg("no frame header".into()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let out = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => pixels,
        jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
        jpeg_decoder::PixelFormat::L16 => pixels.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        jpeg_decoder::PixelFormat::CMYK32 => {
            return Err(ImageError::Jpeg("CMYK JPEG is not supported".into()));
        }
    };
    RgbImage::new(w, h, out).map_err(|e| ImageError::Jpeg(e.to_string()))
}

/// One entry of OpenCV's area table: destination index, source index, weight.
#[derive(Clone, Copy, Debug)]
struct AreaTab {
    di: usize,
    si: usize,
    alpha: f32,
}

/// `computeResizeAreaTab` (indices in elements, i.e. already times `cn`).
fn area_tab(ssize: usize, dsize: usize, cn: usize, scale: f64) -> Vec<AreaTab> {
    let mut tab = Vec::with_capacity(ssize * 2);
    for dx in 0..dsize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell_width = scale.min(ssize as f64 - fsx1);
        let mut sx1 = fsx1.ceil() as i64;
        let mut sx2 = fsx2.floor() as i64;
        sx2 = sx2.min(ssize as i64 - 1);
        sx1 = sx1.min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 && sx1 >= 1 {
            tab.push(AreaTab { di: dx * cn, si: (sx1 - 1) as usize * cn, alpha: ((sx1 as f64 - fsx1) / cell_width) as f32 });
        }
        for sx in sx1.max(0)..sx2 {
            tab.push(AreaTab { di: dx * cn, si: sx as usize * cn, alpha: (1.0 / cell_width) as f32 });
        }
        if fsx2 - sx2 as f64 > 1e-3 && sx2 >= 0 {
            let w = (fsx2 - sx2 as f64).min(1.0).min(cell_width) / cell_width;
            tab.push(AreaTab { di: dx * cn, si: sx2 as usize * cn, alpha: w as f32 });
        }
    }
    tab
}

/// OpenCV's `saturate_cast<uchar>(float)`: round half to even (cvRound), clamp to 0..255.
#[inline]
fn saturate_u8(v: f32) -> u8 {
    let r = v.round_ties_even();
    if r <= 0.0 {
        0
    } else if r >= 255.0 {
        255
    } else {
        r as u8
    }
}

/// `cv2.resize(src, (dw, dh), interpolation=cv2.INTER_AREA)` for an 8-bit (sh, sw, cn) image
/// (row-major, interleaved channels); see the module docs. Downscaling (or equal size) only.
pub fn resize_area_u8(src: &[u8], sh: usize, sw: usize, cn: usize, dh: usize, dw: usize) -> Result<Vec<u8>, ImageError> {
    if cn == 0 || sh == 0 || sw == 0 || dh == 0 || dw == 0 {
        return Err(ImageError::Invalid(format!("resize {sh}x{sw}x{cn} -> {dh}x{dw}: empty size")));
    }
    if sh.checked_mul(sw).and_then(|n| n.checked_mul(cn)) != Some(src.len()) {
        return Err(ImageError::Invalid(format!("{} bytes for a {sh}x{sw}x{cn} image", src.len())));
    }
    if dh == sh && dw == sw {
        return Ok(src.to_vec());
    }
    if dh > sh || dw > sw {
        return Err(ImageError::Upscale { src: (sh, sw), dst: (dh, dw) });
    }
    // exactly OpenCV's scale computation: inv_scale = dsize / ssize, scale = 1 / inv_scale
    let scale_x = 1.0 / (dw as f64 / sw as f64);
    let scale_y = 1.0 / (dh as f64 / sh as f64);
    let iscale_x = scale_x.round_ties_even() as usize;
    let iscale_y = scale_y.round_ties_even() as usize;
    let is_area_fast = (scale_x - iscale_x as f64).abs() < f64::EPSILON && (scale_y - iscale_y as f64).abs() < f64::EPSILON;
    let mut dst = vec![0u8; dh * dw * cn];
    if is_area_fast {
        area_fast(src, sh, sw, cn, &mut dst, dh, dw, iscale_x, iscale_y);
    } else {
        area_general(src, sh, sw, cn, &mut dst, dh, dw, scale_x, scale_y);
    }
    Ok(dst)
}

/// `resizeAreaFast_Invoker` for integer factors (the block always lies inside the source
/// for the sizes that reach here: dst * scale == src).
#[allow(clippy::too_many_arguments)]
fn area_fast(src: &[u8], sh: usize, sw: usize, cn: usize, dst: &mut [u8], dh: usize, dw: usize, sx: usize, sy: usize) {
    let row = sw * cn;
    let drow = dw * cn;
    let area = sx * sy;
    let scale = 1.0f32 / area as f32;
    let dwidth1 = (sw / sx) * cn;
    for dy in 0..dh {
        let sy0 = dy * sy;
        let out = &mut dst[dy * drow..(dy + 1) * drow];
        if sy0 >= sh {
            out.iter_mut().for_each(|v| *v = 0);
            continue;
        }
        let full_rows = sy0 + sy <= sh;
        let w = if full_rows { dwidth1.min(drow) } else { 0 };
        if sx == 2 && sy == 2 && cn != 2 && w > 0 {
            let (r0, r1) = (&src[sy0 * row..(sy0 + 1) * row], &src[(sy0 + 1) * row..(sy0 + 2) * row]);
            for (dx, o) in out.iter_mut().enumerate().take(w) {
                let c = dx % cn;
                let i = (dx - c) * 2 + c;
                let s = u32::from(r0[i]) + u32::from(r0[i + cn]) + u32::from(r1[i]) + u32::from(r1[i + cn]);
                *o = ((s + 2) >> 2) as u8;
            }
        } else {
            for (dx, o) in out.iter_mut().enumerate().take(w) {
                let c = dx % cn;
                let x0 = (dx - c) * sx + c;
                let mut sum: i32 = 0;
                for k in 0..sy {
                    let r = &src[(sy0 + k) * row..(sy0 + k + 1) * row];
                    for j in 0..sx {
                        sum += i32::from(r[x0 + j * cn]);
                    }
                }
                *o = saturate_u8(sum as f32 * scale);
            }
        }
        // partial blocks at the right / bottom edge: mean of what lies inside the source
        for (dx, o) in out.iter_mut().enumerate().skip(w) {
            let c = dx % cn;
            let sx0 = (dx - c) * sx + c;
            let (mut sum, mut count) = (0i32, 0i32);
            for k in 0..sy {
                if sy0 + k >= sh {
                    break;
                }
                for j in 0..sx {
                    let x = sx0 + j * cn;
                    if x >= row {
                        break;
                    }
                    sum += i32::from(src[(sy0 + k) * row + x]);
                    count += 1;
                }
            }
            *o = if count > 0 { saturate_u8(sum as f32 / count as f32) } else { 0 };
        }
    }
}

/// `ResizeArea_Invoker<uchar, float>`: separable area weights, f32 accumulation.
#[allow(clippy::too_many_arguments)]
fn area_general(src: &[u8], sh: usize, sw: usize, cn: usize, dst: &mut [u8], dh: usize, dw: usize, sx: f64, sy: f64) {
    let xtab = area_tab(sw, dw, cn, sx);
    let ytab = area_tab(sh, dh, 1, sy);
    let row = sw * cn;
    let drow = dw * cn;
    let mut buf = vec![0f32; drow];
    let mut sum = vec![0f32; drow];
    let Some(first) = ytab.first() else { return };
    let mut prev_dy = first.di;
    let flush = |dst: &mut [u8], dy: usize, sum: &[f32]| {
        if dy < dh {
            for (o, &s) in dst[dy * drow..(dy + 1) * drow].iter_mut().zip(sum) {
                *o = saturate_u8(s);
            }
        }
    };
    for t in &ytab {
        let beta = t.alpha;
        let (dy, syi) = (t.di, t.si);
        let s = &src[syi * row..(syi + 1) * row];
        buf.iter_mut().for_each(|v| *v = 0.0);
        for x in &xtab {
            let (sxn, dxn, alpha) = (x.si, x.di, x.alpha);
            for c in 0..cn {
                buf[dxn + c] += f32::from(s[sxn + c]) * alpha;
            }
        }
        if dy != prev_dy {
            flush(dst, prev_dy, &sum);
            for (sv, &bv) in sum.iter_mut().zip(&buf) {
                *sv = beta * bv;
            }
            prev_dy = dy;
        } else {
            for (sv, &bv) in sum.iter_mut().zip(&buf) {
                *sv += beta * bv;
            }
        }
    }
    flush(dst, prev_dy, &sum);
}

/// [`resize_area_u8`] on an RGB image.
pub fn resize_area(img: &RgbImage, height: usize, width: usize) -> Result<RgbImage, ImageError> {
    let data = resize_area_u8(&img.data, img.height, img.width, 3, height, width)?;
    RgbImage::new(width, height, data)
}

/// Decode and bring to the model's input size (`resize_area` when the size differs), the
/// pixels `dap.data.kitti.load_image(path, height, width)` gives the trainer.
pub fn prepare(encoding: ImageEncoding, width: u32, height: u32, step: u32, data: &[u8], out_h: usize, out_w: usize) -> Result<RgbImage, ImageError> {
    let img = decode(encoding, width, height, step, data)?;
    if img.height == out_h && img.width == out_w {
        return Ok(img);
    }
    resize_area(&img, out_h, out_w)
}

/// (3, H, W) float32 planes in [0, 1]: `x as f32 / 255.0`, as `images.astype(np.float32) /
/// 255.0` in dap.data.windows (the model subtracts 0.5 itself).
pub fn to_chw_f32(img: &RgbImage) -> Vec<f32> {
    let plane = img.width * img.height;
    let mut out = vec![0f32; plane * 3];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = f32::from(px[c]) / 255.0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_encodings_and_step() {
        // 2x2, step 8 (2 bytes of padding per row)
        let bgr = [1, 2, 3, 4, 5, 6, 99, 99, 7, 8, 9, 10, 11, 12, 99, 99];
        let img = decode(ImageEncoding::Bgr8, 2, 2, 8, &bgr).expect("bgr8");
        assert_eq!(img.data, vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        let rgb = decode(ImageEncoding::Rgb8, 2, 2, 8, &bgr).expect("rgb8");
        assert_eq!(rgb.pixel(1, 1), Some([10, 11, 12]));
        let mono = decode(ImageEncoding::Mono8, 3, 1, 3, &[5, 6, 7]).expect("mono8");
        assert_eq!(mono.data, vec![5, 5, 5, 6, 6, 6, 7, 7, 7]);
        let bgra = decode(ImageEncoding::Bgra8, 1, 1, 4, &[1, 2, 3, 4]).expect("bgra8");
        assert_eq!(bgra.data, vec![3, 2, 1]);
        // the last row needs no padding
        assert!(decode(ImageEncoding::Rgb8, 2, 2, 8, &bgr[..14]).is_ok());
        assert!(decode(ImageEncoding::Rgb8, 2, 2, 8, &bgr[..13]).is_err());
        assert!(decode(ImageEncoding::Rgb8, 2, 2, 5, &bgr).is_err());
        assert!(decode(ImageEncoding::Rgb8, 0, 2, 6, &bgr).is_err());
    }

    #[test]
    fn garbage_compressed_is_an_error() {
        assert!(matches!(decode(ImageEncoding::Png, 0, 0, 0, b"not a png"), Err(ImageError::Png(_))));
        assert!(matches!(decode(ImageEncoding::Jpeg, 0, 0, 0, b"\xff\xd8\xff garbage"), Err(ImageError::Jpeg(_))));
        assert!(matches!(decode(ImageEncoding::Png, 0, 0, 0, &[]), Err(ImageError::Png(_))));
    }

    #[test]
    fn resize_rules() {
        let img = RgbImage::new(4, 2, (0..24).collect()).expect("img");
        assert_eq!(resize_area(&img, 2, 4).expect("copy"), img);
        assert!(matches!(resize_area(&img, 3, 4), Err(ImageError::Upscale { .. })));
        assert!(matches!(resize_area(&img, 1, 5), Err(ImageError::Upscale { .. })));
        assert!(resize_area(&img, 0, 2).is_err());
        // 2x2 blocks: (a+b+c+d+2)>>2
        let out = resize_area(&img, 1, 2).expect("half");
        let mean = |a: u32, b: u32, c: u32, d: u32| ((a + b + c + d + 2) >> 2) as u8;
        assert_eq!(out.data[0], mean(0, 3, 12, 15));
        assert_eq!(out.data[5], mean(8, 11, 20, 23));
    }

    #[test]
    fn constant_image_stays_constant_at_any_factor() {
        for (sh, sw, dh, dw) in [(7, 11, 3, 5), (376, 1241, 64, 128), (10, 10, 10, 3), (9, 6, 3, 2)] {
            let img = RgbImage::new(sw, sh, vec![137; sh * sw * 3]).expect("img");
            let out = resize_area(&img, dh, dw).expect("resize");
            assert!(out.data.iter().all(|&v| v == 137), "{sh}x{sw} -> {dh}x{dw}");
        }
    }

    #[test]
    fn chw_f32() {
        let img = RgbImage::new(2, 1, vec![0, 51, 255, 1, 2, 3]).expect("img");
        let t = to_chw_f32(&img);
        assert_eq!(t, vec![0.0, 1.0 / 255.0, 51.0 / 255.0, 2.0 / 255.0, 1.0, 3.0 / 255.0]);
    }
}
