//! A small CDR decoder for exactly the ROS 2 messages the runtime reads.
//!
//! Layout: a 4-byte encapsulation header (byte 1 = representation id: 0x00 CDR big-endian,
//! 0x01 CDR little-endian, 0x06 / 0x07 plain XCDR2 big / little-endian), then the
//! payload. Primitives are aligned to their size relative to the payload start (after the
//! header), capped at 4 bytes in XCDR2. Strings: u32 length including the terminating NUL,
//! the bytes, the NUL. Sequences: u32 element count, then the elements. Fixed arrays: the
//! elements only. Every read is bounds-checked: a short payload is a [`CdrError`] naming the
//! field, never a panic.

use std::fmt;

/// A decoding failure: which field, where, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CdrError {
    /// Message type and field path, e.g. "sensor_msgs/msg/Image.data".
    pub field: String,
    /// Byte offset in the payload (after the encapsulation header).
    pub offset: usize,
    pub detail: String,
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CDR field {} at payload offset {}: {}", self.field, self.offset, self.detail)
    }
}

impl std::error::Error for CdrError {}

pub type CdrResult<T> = Result<T, CdrError>;

/// builtin_interfaces/Time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// sec * 1e9 + nanosec.
    pub fn to_ns(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// std_msgs/Header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// sensor_msgs/Image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// sensor_msgs/CompressedImage.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// sensor_msgs/Imu. Vectors are (x, y, z); the quaternion (x, y, z, w).
#[derive(Clone, Debug, PartialEq)]
pub struct Imu {
    pub header: Header,
    pub orientation: [f64; 4],
    pub orientation_covariance: [f64; 9],
    pub angular_velocity: [f64; 3],
    pub angular_velocity_covariance: [f64; 9],
    pub linear_acceleration: [f64; 3],
    pub linear_acceleration_covariance: [f64; 9],
}

/// sensor_msgs/NavSatFix (status flattened: NavSatStatus.status and .service).
#[derive(Clone, Debug, PartialEq)]
pub struct NavSatFix {
    pub header: Header,
    pub status: i8,
    pub service: u16,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub position_covariance: [f64; 9],
    pub position_covariance_type: u8,
}

/// A cursor over one CDR payload.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    little_endian: bool,
    max_align: usize,
    msg: &'static str,
}

impl<'a> CdrReader<'a> {
    /// Check the encapsulation header of `data` (a whole serialized message) and position the
    /// cursor at the payload. `msg` names the message type in errors.
    pub fn new(data: &'a [u8], msg: &'static str) -> CdrResult<Self> {
        let err = |detail: String| CdrError { field: format!("{msg} (encapsulation header)"), offset: 0, detail };
        if data.len() < 4 {
            return Err(err(format!("message is {} bytes, shorter than the 4-byte header", data.len())));
        }
        let (little_endian, max_align) = match (data[0], data[1]) {
            (0x00, 0x00) => (false, 8),
            (0x00, 0x01) => (true, 8),
            (0x00, 0x06) => (false, 4),
            (0x00, 0x07) => (true, 4),
            (a, b) => {
                return Err(err(format!(
                    "unsupported representation id 0x{a:02x}{b:02x} (supported: CDR_BE 0x0000, CDR_LE 0x0001, \
                     PLAIN_CDR2_BE 0x0006, PLAIN_CDR2_LE 0x0007)"
                )))
            }
        };
        Ok(CdrReader { buf: &data[4..], pos: 0, little_endian, max_align, msg })
    }

    fn error(&self, field: &str, detail: String) -> CdrError {
        CdrError { field: format!("{}.{}", self.msg, field), offset: self.pos, detail }
    }

    /// Bytes of the payload after the cursor.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    fn align(&mut self, size: usize, field: &str) -> CdrResult<()> {
        let a = size.min(self.max_align);
        let pad = (a - self.pos % a) % a;
        if pad > self.remaining() {
            return Err(self.error(field, format!("payload ends inside the alignment padding ({} bytes)", self.buf.len())));
        }
        self.pos += pad;
        Ok(())
    }

    fn take(&mut self, n: usize, field: &str) -> CdrResult<&'a [u8]> {
        if n > self.remaining() {
            return Err(self.error(
                field,
                format!("truncated payload: needs {n} bytes, {} left of {}", self.remaining(), self.buf.len()),
            ));
        }
        let out = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn fixed<const N: usize>(&mut self, field: &str) -> CdrResult<[u8; N]> {
        self.align(N, field)?;
        let bytes = self.take(N, field)?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        if !self.little_endian {
            out.reverse();
        }
        Ok(out)
    }

    pub fn u8(&mut self, field: &str) -> CdrResult<u8> {
        Ok(self.take(1, field)?[0])
    }

    pub fn i8(&mut self, field: &str) -> CdrResult<i8> {
        Ok(i8::from_le_bytes([self.u8(field)?]))
    }

    pub fn u16(&mut self, field: &str) -> CdrResult<u16> {
        Ok(u16::from_le_bytes(self.fixed::<2>(field)?))
    }

    pub fn u32(&mut self, field: &str) -> CdrResult<u32> {
        Ok(u32::from_le_bytes(self.fixed::<4>(field)?))
    }

    pub fn i32(&mut self, field: &str) -> CdrResult<i32> {
        Ok(i32::from_le_bytes(self.fixed::<4>(field)?))
    }

    pub fn f64(&mut self, field: &str) -> CdrResult<f64> {
        Ok(f64::from_le_bytes(self.fixed::<8>(field)?))
    }

    pub fn f64_array<const N: usize>(&mut self, field: &str) -> CdrResult<[f64; N]> {
        let mut out = [0.0; N];
        for v in out.iter_mut() {
            *v = self.f64(field)?;
        }
        Ok(out)
    }

    /// A string: u32 length (including the NUL), bytes, NUL. A length of 0 is read as "".
    /// Invalid UTF-8 is replaced (U+FFFD), not an error.
    pub fn string(&mut self, field: &str) -> CdrResult<String> {
        let len = self.u32(field)? as usize;
        if len == 0 {
            return Ok(String::new());
        }
        let bytes = self.take(len, field)?;
        let text = match bytes.split_last() {
            Some((0, text)) => text,
            _ => return Err(self.error(field, format!("string of {len} bytes is not NUL-terminated"))),
        };
        Ok(String::from_utf8_lossy(text).into_owned())
    }

    /// `sequence<uint8>`: u32 count, then the bytes.
    pub fn bytes(&mut self, field: &str) -> CdrResult<Vec<u8>> {
        let len = self.u32(field)? as usize;
        Ok(self.take(len, field)?.to_vec())
    }

    pub fn time(&mut self, field: &str) -> CdrResult<Time> {
        let sec = self.i32(field)?;
        let nanosec = self.u32(field)?;
        Ok(Time { sec, nanosec })
    }

    pub fn header(&mut self) -> CdrResult<Header> {
        let stamp = self.time("header.stamp")?;
        let frame_id = self.string("header.frame_id")?;
        Ok(Header { stamp, frame_id })
    }
}

pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
pub const IMU: &str = "sensor_msgs/msg/Imu";
pub const NAV_SAT_FIX: &str = "sensor_msgs/msg/NavSatFix";

/// Decode a serialized sensor_msgs/msg/Image (with its encapsulation header).
pub fn decode_image(data: &[u8]) -> CdrResult<Image> {
    let mut r = CdrReader::new(data, IMAGE)?;
    let header = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let is_bigendian = r.u8("is_bigendian")?;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    Ok(Image { header, height, width, encoding, is_bigendian, step, data })
}

/// Decode a serialized sensor_msgs/msg/CompressedImage.
pub fn decode_compressed_image(data: &[u8]) -> CdrResult<CompressedImage> {
    let mut r = CdrReader::new(data, COMPRESSED_IMAGE)?;
    let header = r.header()?;
    let format = r.string("format")?;
    let data = r.bytes("data")?;
    Ok(CompressedImage { header, format, data })
}

/// Decode a serialized sensor_msgs/msg/Imu.
pub fn decode_imu(data: &[u8]) -> CdrResult<Imu> {
    let mut r = CdrReader::new(data, IMU)?;
    let header = r.header()?;
    Ok(Imu {
        header,
        orientation: r.f64_array::<4>("orientation")?,
        orientation_covariance: r.f64_array::<9>("orientation_covariance")?,
        angular_velocity: r.f64_array::<3>("angular_velocity")?,
        angular_velocity_covariance: r.f64_array::<9>("angular_velocity_covariance")?,
        linear_acceleration: r.f64_array::<3>("linear_acceleration")?,
        linear_acceleration_covariance: r.f64_array::<9>("linear_acceleration_covariance")?,
    })
}

/// Decode a serialized sensor_msgs/msg/NavSatFix.
pub fn decode_nav_sat_fix(data: &[u8]) -> CdrResult<NavSatFix> {
    let mut r = CdrReader::new(data, NAV_SAT_FIX)?;
    let header = r.header()?;
    let status = r.i8("status.status")?;
    let service = r.u16("status.service")?;
    Ok(NavSatFix {
        header,
        status,
        service,
        latitude: r.f64("latitude")?,
        longitude: r.f64("longitude")?,
        altitude: r.f64("altitude")?,
        position_covariance: r.f64_array::<9>("position_covariance")?,
        position_covariance_type: r.u8("position_covariance_type")?,
    })
}

#[cfg(test)]
mod tests {
    //! Payloads serialized by Python's mcap_ros2 (tests/fixtures/streams/make_fixtures.py
    //! prints them: `--cdr-hex`).
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len() / 2).map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap_or(0)).collect()
    }

    include!("cdr_fixtures.rs");

    #[test]
    fn image_from_python() {
        let m = decode_image(&hex(IMAGE_HEX)).expect("decodes");
        assert_eq!(m.header.stamp, Time { sec: 1_600_000_001, nanosec: 250_000_000 });
        assert_eq!(m.header.frame_id, "camera");
        assert_eq!((m.height, m.width, m.encoding.as_str(), m.is_bigendian, m.step), (2, 3, "rgb8", 0, 9));
        assert_eq!(m.data, (0u8..18).map(|v| v * 7).collect::<Vec<_>>());
    }

    #[test]
    fn compressed_image_from_python() {
        let m = decode_compressed_image(&hex(COMPRESSED_HEX)).expect("decodes");
        assert_eq!(m.header.stamp.to_ns(), 1_600_000_000_000_000_007);
        assert_eq!(m.header.frame_id, "cam");
        assert_eq!(m.format, "png");
        assert_eq!(m.data, vec![0x89, b'P', b'N', b'G', 1, 2, 3]);
    }

    #[test]
    fn imu_from_python() {
        let m = decode_imu(&hex(IMU_HEX)).expect("decodes");
        assert_eq!(m.header.frame_id, "imu");
        assert_eq!(m.header.stamp, Time { sec: 1_600_000_000, nanosec: 10_000_000 });
        assert_eq!(m.orientation, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(m.orientation_covariance[0], -1.0);
        assert_eq!(m.angular_velocity, [0.125, -0.25, 1e-3]);
        assert_eq!(m.linear_acceleration, [0.5, -1.5, 9.81]);
        assert_eq!(m.linear_acceleration_covariance[8], 0.75);
    }

    #[test]
    fn nav_sat_fix_from_python() {
        let m = decode_nav_sat_fix(&hex(NAVSATFIX_HEX)).expect("decodes");
        assert_eq!((m.status, m.service), (-1, 1));
        assert_eq!((m.latitude, m.longitude, m.altitude), (49.011, 8.416, 112.5));
        assert_eq!(m.position_covariance[4], 2.0);
        assert_eq!(m.position_covariance_type, 2);
        assert_eq!(m.header.frame_id, "gnss");
    }

    #[test]
    fn every_truncation_is_an_error() {
        for (name, payload) in [("image", IMAGE_HEX), ("compressed", COMPRESSED_HEX), ("imu", IMU_HEX), ("fix", NAVSATFIX_HEX)] {
            let full = hex(payload);
            for cut in 0..full.len() {
                let short = &full[..cut];
                let result = match name {
                    "image" => decode_image(short).map(|_| ()),
                    "compressed" => decode_compressed_image(short).map(|_| ()),
                    "imu" => decode_imu(short).map(|_| ()),
                    _ => decode_nav_sat_fix(short).map(|_| ()),
                };
                // NavSatFix ends with a u8 after 8-aligned data, so every cut loses a field
                assert!(result.is_err(), "{name} cut at {cut} of {} decoded", full.len());
            }
        }
    }

    #[test]
    fn truncated_error_names_the_field() {
        let full = hex(IMAGE_HEX);
        let err = decode_image(&full[..full.len() - 3]).expect_err("short");
        assert!(err.field.ends_with("Image.data"), "{err}");
        assert!(err.to_string().contains("truncated payload"), "{err}");
    }

    #[test]
    fn bad_header_and_huge_lengths() {
        let mut bad = hex(IMU_HEX);
        bad[1] = 0x09;
        let err = decode_imu(&bad).expect_err("representation");
        assert!(err.to_string().contains("0x0009"), "{err}");
        // a sequence length far past the payload: an error, not an allocation
        let mut huge = hex(COMPRESSED_HEX);
        let n = huge.len();
        // data length field sits 4+7 bytes before the end (u32 length + 7 data bytes)
        huge[n - 11..n - 7].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_compressed_image(&huge).is_err());
    }

    #[test]
    fn big_endian_and_xcdr2() {
        // Header{stamp 1.5 s, frame "a"}, status -1, service 1, lat/lon/alt, cov, type 3
        fn build(be: bool, cdr2: bool) -> Vec<u8> {
            let mut out = vec![0u8, if cdr2 { if be { 6 } else { 7 } } else if be { 0 } else { 1 }, 0, 0];
            let mut p: Vec<u8> = Vec::new();
            let align = |p: &mut Vec<u8>, n: usize| {
                let a = if cdr2 { n.min(4) } else { n };
                while !p.len().is_multiple_of(a) {
                    p.push(0);
                }
            };
            let put = |p: &mut Vec<u8>, b: &[u8]| {
                if be {
                    p.extend(b.iter().rev())
                } else {
                    p.extend_from_slice(b)
                }
            };
            align(&mut p, 4);
            put(&mut p, &1i32.to_le_bytes());
            put(&mut p, &500_000_000u32.to_le_bytes());
            put(&mut p, &2u32.to_le_bytes());
            p.extend_from_slice(b"a\0");
            p.push((-1i8) as u8);
            align(&mut p, 2);
            put(&mut p, &1u16.to_le_bytes());
            for v in [1.0f64, 2.0, 3.0].iter().chain([0.5f64; 9].iter()) {
                align(&mut p, 8);
                put(&mut p, &v.to_le_bytes());
            }
            p.push(3);
            out.extend(p);
            out
        }
        for (be, cdr2) in [(false, false), (true, false), (false, true), (true, true)] {
            let m = decode_nav_sat_fix(&build(be, cdr2)).expect("decodes");
            assert_eq!(m.header.stamp.to_ns(), 1_500_000_000);
            assert_eq!(m.header.frame_id, "a");
            assert_eq!((m.status, m.service, m.latitude, m.longitude, m.altitude), (-1, 1, 1.0, 2.0, 3.0));
            assert_eq!(m.position_covariance, [0.5; 9]);
            assert_eq!(m.position_covariance_type, 3);
        }
    }
}
