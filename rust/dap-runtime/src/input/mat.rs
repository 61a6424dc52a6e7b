//! A small, careful MATLAB v5 (.mat) reader: enough to read a real numeric 2-D matrix by
//! name, as KITTI's `imus/XX.mat` (`imu_data_interp`) needs.
//!
//! Handles what MATLAB and scipy write: the 128-byte header (either byte order, from the
//! "IM"/"MI" indicator), top-level elements as miMATRIX (scipy's default) or miCOMPRESSED
//! (zlib, MATLAB's default and KITTI's files), the small-element tag form, any numeric class
//! and any numeric storage type (MATLAB stores a double array in a narrower type when the
//! values fit). Not handled (a clear error when the wanted variable is one): complex, sparse,
//! cell, struct, char, logical arrays, and v7.3 (HDF5) files. Every length is checked
//! against the buffer; decompressed elements are capped at [`MAX_ELEMENT_BYTES`].

use std::io::Read;

/// Largest decompressed element accepted (bytes).
pub const MAX_ELEMENT_BYTES: u64 = 1 << 31;

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

const CLASS_NAMES: [&str; 16] = [
    "unknown", "cell", "struct", "object", "char", "sparse", "double", "single", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64",
];

/// A real 2-D matrix, row-major here (MATLAB stores columns; [`MatMatrix::get`] hides it).
#[derive(Clone, Debug, PartialEq)]
pub struct MatMatrix {
    pub rows: usize,
    pub cols: usize,
    /// rows * cols values, row-major.
    pub data: Vec<f64>,
}

impl MatMatrix {
    pub fn get(&self, row: usize, col: usize) -> Option<f64> {
        if row < self.rows && col < self.cols {
            self.data.get(row * self.cols + col).copied()
        } else {
            None
        }
    }

    pub fn row(&self, row: usize) -> Option<&[f64]> {
        if row < self.rows {
            self.data.get(row * self.cols..(row + 1) * self.cols)
        } else {
            None
        }
    }
}

/// What a .mat file holds at top level: names and (for matrices) class and dimensions.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MatVariable {
    pub name: String,
    pub class: String,
    pub dims: Vec<usize>,
}

#[derive(Clone, Copy)]
struct Endian {
    little: bool,
}

impl Endian {
    fn u32(self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.little {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        }
    }
}

/// A cursor over a byte slice where every read is checked.
struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    e: Endian,
}

/// One data element: type, payload.
struct Element<'a> {
    ty: u32,
    data: &'a [u8],
}

impl<'a> Cursor<'a> {
    fn done(&self) -> bool {
        self.pos >= self.buf.len()
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len()).ok_or_else(|| {
            format!("truncated: {what} needs {n} bytes at offset {}, {} left", self.pos, self.buf.len() - self.pos)
        })?;
        let out = &self.buf[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    /// Read one tagged element (full or small form); full-form payloads are padded to 8
    /// bytes except inside compressed data's last element (padding may be absent at the end).
    fn element(&mut self, what: &str) -> Result<Element<'a>, String> {
        let tag = self.take(4, what)?;
        let first = self.e.u32(tag);
        if first >> 16 != 0 {
            // small data element: 2 bytes type, 2 bytes length, 4 bytes data
            // (the u32 read in the file's byte order holds nbytes << 16 | type in both orders)
            let (ty, n) = (first & 0xffff, (first >> 16) as usize);
            let data = self.take(4, what)?;
            if n > 4 {
                return Err(format!("{what}: small element claims {n} bytes (at most 4)"));
            }
            return Ok(Element { ty, data: &data[..n] });
        }
        let n = self.e.u32(self.take(4, what)?) as usize;
        let data = self.take(n, what)?;
        if first != MI_COMPRESSED {
            let pad = (8 - n % 8) % 8;
            self.pos = (self.pos + pad).min(self.buf.len());
        }
        Ok(Element { ty: first, data })
    }
}

fn numeric(ty: u32, data: &[u8], e: Endian, what: &str) -> Result<Vec<f64>, String> {
    let size = match ty {
        MI_INT8 | MI_UINT8 => 1,
        MI_INT16 | MI_UINT16 => 2,
        MI_INT32 | MI_UINT32 | MI_SINGLE => 4,
        MI_DOUBLE | MI_INT64 | MI_UINT64 => 8,
        other => return Err(format!("{what}: data type {other} is not numeric")),
    };
    if !data.len().is_multiple_of(size) {
        return Err(format!("{what}: {} bytes is not a whole number of {size}-byte values", data.len()));
    }
    let out = data
        .chunks_exact(size)
        .map(|c| {
            let mut b = [0u8; 8];
            b[..size].copy_from_slice(c);
            if !e.little {
                b[..size].reverse();
            }
            match ty {
                MI_INT8 => f64::from(b[0] as i8),
                MI_UINT8 => f64::from(b[0]),
                MI_INT16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
                MI_UINT16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
                MI_INT32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                MI_UINT32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                MI_SINGLE => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                MI_INT64 => i64::from_le_bytes(b) as f64,
                MI_UINT64 => u64::from_le_bytes(b) as f64,
                _ => f64::from_le_bytes(b),
            }
        })
        .collect();
    Ok(out)
}

/// A parsed miMATRIX header (flags, dims, name) and a cursor at its data.
struct MatrixHead<'a> {
    class: u8,
    complex: bool,
    logical: bool,
    dims: Vec<usize>,
    name: String,
    rest: Cursor<'a>,
}

fn matrix_head<'a>(data: &'a [u8], e: Endian) -> Result<MatrixHead<'a>, String> {
    let mut c = Cursor { buf: data, pos: 0, e };
    let flags = c.element("array flags")?;
    if flags.ty != MI_UINT32 || flags.data.len() < 8 {
        return Err("array flags element malformed".into());
    }
    let f = e.u32(&flags.data[..4]);
    let class = (f & 0xff) as u8;
    let complex = f & 0x0800 != 0;
    let logical = f & 0x0200 != 0;
    let dims_el = c.element("dimensions")?;
    if dims_el.ty != MI_INT32 || dims_el.data.len() % 4 != 0 || dims_el.data.len() < 8 {
        return Err("dimensions element malformed".into());
    }
    let mut dims = Vec::new();
    for chunk in dims_el.data.chunks_exact(4) {
        let d = e.u32(chunk) as i32;
        if d < 0 {
            return Err(format!("negative dimension {d}"));
        }
        dims.push(d as usize);
    }
    let name_el = c.element("array name")?;
    if name_el.ty != MI_INT8 && name_el.ty != MI_UINT8 {
        return Err("array name element malformed".into());
    }
    let name = String::from_utf8_lossy(name_el.data).trim_end_matches('\0').to_string();
    Ok(MatrixHead { class, complex, logical, dims, name, rest: c })
}

fn class_name(class: u8) -> String {
    CLASS_NAMES.get(class as usize).map(|s| s.to_string()).unwrap_or_else(|| format!("class {class}"))
}

/// Visit every top-level variable: `f(head)` may return Some(result) to stop.
fn for_each_variable<T>(
    bytes: &[u8],
    mut f: impl FnMut(MatrixHead<'_>) -> Result<Option<T>, String>,
) -> Result<Option<T>, String> {
    if bytes.len() < 128 {
        return Err(format!("{} bytes: too short for a MATLAB v5 header (128 bytes)", bytes.len()));
    }
    let version = (&bytes[124..126], &bytes[126..128]);
    if matches!(version, ([0x00, 0x02], b"IM") | ([0x02, 0x00], b"MI")) {
        return Err("MATLAB v7.3 (HDF5) file: save it with -v7 or scipy.io.savemat".into());
    }
    let e = match &bytes[126..128] {
        b"IM" => Endian { little: true },
        b"MI" => Endian { little: false },
        other => return Err(format!("not a MATLAB v5 file (endian indicator {other:?}, expected \"IM\" or \"MI\")")),
    };
    let mut top = Cursor { buf: bytes, pos: 128, e };
    while !top.done() {
        let el = top.element("top-level element")?;
        match el.ty {
            MI_MATRIX => {
                if let Some(out) = f(matrix_head(el.data, e)?)? {
                    return Ok(Some(out));
                }
            }
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                flate2::read::ZlibDecoder::new(el.data)
                    .take(MAX_ELEMENT_BYTES)
                    .read_to_end(&mut inflated)
                    .map_err(|err| format!("compressed element at offset {}: {err}", top.pos - el.data.len()))?;
                let mut inner = Cursor { buf: &inflated, pos: 0, e };
                let el = inner.element("compressed element")?;
                if el.ty == MI_MATRIX {
                    if let Some(out) = f(matrix_head(el.data, e)?)? {
                        return Ok(Some(out));
                    }
                }
            }
            _ => {} // other top-level elements carry no variables we read
        }
    }
    Ok(None)
}

/// The variables of a .mat file (name, class, dims), in file order.
pub fn list_variables(bytes: &[u8]) -> Result<Vec<MatVariable>, String> {
    let mut out = Vec::new();
    for_each_variable::<()>(bytes, |h| {
        out.push(MatVariable { name: h.name, class: class_name(h.class), dims: h.dims });
        Ok(None)
    })?;
    Ok(out)
}

/// Read the real numeric 2-D matrix `name` from the bytes of a .mat file. Errors: file not
/// v5, variable missing (listing the variables found), not a real numeric 2-D matrix, data
/// length not rows * cols.
pub fn read_matrix(bytes: &[u8], name: &str) -> Result<MatMatrix, String> {
    let found = for_each_variable(bytes, |mut h| {
        if h.name != name {
            return Ok(None);
        }
        let numeric_class = (6..=15).contains(&h.class);
        if !numeric_class || h.logical {
            let what = if h.logical { "logical".to_string() } else { class_name(h.class) };
            return Err(format!("variable {name:?} is a {what} array, expected a numeric matrix"));
        }
        if h.complex {
            return Err(format!("variable {name:?} is complex, expected a real matrix"));
        }
        if h.dims.len() != 2 {
            return Err(format!("variable {name:?} has {} dimensions {:?}, expected 2", h.dims.len(), h.dims));
        }
        let (rows, cols) = (h.dims[0], h.dims[1]);
        let real = h.rest.element("real part")?;
        let values = numeric(real.ty, real.data, h.rest.e, "real part")?;
        if Some(values.len()) != rows.checked_mul(cols) {
            return Err(format!("variable {name:?}: {} values for dimensions {rows}x{cols}", values.len()));
        }
        // column-major -> row-major
        let mut data = vec![0.0; values.len()];
        for c in 0..cols {
            for r in 0..rows {
                data[r * cols + c] = values[c * rows + r];
            }
        }
        Ok(Some(MatMatrix { rows, cols, data }))
    })?;
    match found {
        Some(m) => Ok(m),
        None => {
            let names: Vec<String> = list_variables(bytes)?.into_iter().map(|v| v.name).collect();
            Err(format!("variable {name:?} not found; variables found: {names:?}"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A little-endian v5 file with one uncompressed double matrix (as scipy writes it).
    fn build(name: &str, rows: usize, cols: usize, values: &[f64], compress: bool) -> Vec<u8> {
        let mut out = vec![b' '; 116];
        out.extend_from_slice(&[0u8; 8]);
        out.extend_from_slice(&[0x00, 0x01]);
        out.extend_from_slice(b"IM");
        let mut m = Vec::new();
        let push = |m: &mut Vec<u8>, ty: u32, data: &[u8]| {
            m.extend_from_slice(&ty.to_le_bytes());
            m.extend_from_slice(&(data.len() as u32).to_le_bytes());
            m.extend_from_slice(data);
            while !m.len().is_multiple_of(8) {
                m.push(0);
            }
        };
        push(&mut m, MI_UINT32, &[6, 0, 0, 0, 0, 0, 0, 0]);
        let dims: Vec<u8> = [rows as i32, cols as i32].iter().flat_map(|d| d.to_le_bytes()).collect();
        push(&mut m, MI_INT32, &dims);
        push(&mut m, MI_INT8, name.as_bytes());
        let vals: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        push(&mut m, MI_DOUBLE, &vals);
        let mut el = Vec::new();
        el.extend_from_slice(&MI_MATRIX.to_le_bytes());
        el.extend_from_slice(&(m.len() as u32).to_le_bytes());
        el.extend_from_slice(&m);
        if compress {
            use std::io::Write;
            let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
            let _ = z.write_all(&el);
            let zipped = z.finish().unwrap_or_default();
            out.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
            out.extend_from_slice(&(zipped.len() as u32).to_le_bytes());
            out.extend_from_slice(&zipped);
        } else {
            out.extend_from_slice(&el);
        }
        out
    }

    #[test]
    fn reads_column_major_doubles() {
        let values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // columns (1,2,3), (4,5,6)
        for compress in [false, true] {
            let m = read_matrix(&build("x", 3, 2, &values, compress), "x").expect("reads");
            assert_eq!((m.rows, m.cols), (3, 2));
            assert_eq!(m.row(0), Some(&[1.0, 4.0][..]));
            assert_eq!(m.get(2, 1), Some(6.0));
        }
    }

    #[test]
    fn errors() {
        let file = build("x", 3, 2, &[0.0; 6], false);
        let err = read_matrix(&file, "y").expect_err("missing");
        assert!(err.contains("\"x\""), "{err}");
        for cut in [10, 128, 140, 200, file.len() - 1] {
            assert!(read_matrix(&file[..cut], "x").is_err(), "cut {cut}");
        }
        let bad = build("x", 3, 3, &[0.0; 6], false);
        assert!(read_matrix(&bad, "x").expect_err("count").contains("6 values"));
        let mut garbage = file.clone();
        garbage[126] = b'X';
        assert!(read_matrix(&garbage, "x").is_err());
        let mut zfile = build("x", 3, 2, &[0.0; 6], true);
        let n = zfile.len();
        zfile[n - 8] ^= 0xff;
        assert!(read_matrix(&zfile, "x").is_err());
    }
}
