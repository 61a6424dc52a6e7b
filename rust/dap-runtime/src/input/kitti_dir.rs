//! A KITTI-layout sequence folder as an event source (docs/DESIGN.md section 5):
//!
//! ```text
//! ROOT/sequences/XX/times.txt         one time (s) per frame, strictly increasing
//! ROOT/sequences/XX/image_2/%06d.png  one image per frame (read lazily, one at a time)
//! ROOT/imus/XX.mat                    imu_data_interp, ((F-1)*10+1, 6) = ax ay az wx wy wz
//! ROOT/gnss/XX.txt                    optional, one line per frame: `lat lon alt` (`nan nan nan`
//!                                     = outage) or `lat lon alt status sigma_h sigma_v`
//! ```
//!
//! A 6-column gnss file (`python -m dap.data.generate`, docs/CONVENTIONS.md "Generator")
//! states each fix's status (1 fix, 0 outage, 2 no report at this frame) and its 1-sigma
//! accuracy in metres (horizontal per axis, vertical; `nan` without a fix); every line has
//! the same number of columns, as `dap.data.kitti.read_gnss_file` requires.
//!
//! Validation follows `dap.data.kitti` (same rules, errors naming the file and 1-based line
//! or row). Ground-truth poses are not read (the runtime does not need them).
//!
//! Stamps (the convention of docs/STREAMS.md, identical to the MCAP converter minus its base
//! epoch): frame k at round(t_k * 1e9) ns; IMU sample 10k + r at
//! round((t_k + (r (t_(k+1) - t_k)) / 10) * 1e9) + delay ns. Events come in stamp order, ties
//! IMU, GNSS, image. GNSS outages are events with status NO_FIX and NaN coordinates; a fix
//! with a stated accuracy carries covariance diag(sigma_h^2, sigma_h^2, sigma_v^2)
//! (DIAGONAL_KNOWN), one without (3-column file) none; a frame of status 2 yields no GNSS
//! event (as `dap.data.to_mcap` writes no message for it).

use std::path::{Path, PathBuf};

use super::mat;
use super::{Event, GnssCovariance, ImageEncoding, InputError, InputResult, StampNs, GNSS_STATUS_FIX, GNSS_STATUS_NO_FIX};

pub const IMU_KEY: &str = "imu_data_interp";
pub const IMU_PER_FRAME: usize = 10;
const IMU_CHANNELS: [&str; 6] = ["ax", "ay", "az", "wx", "wy", "wz"];

/// Status column of a 6-column gnss file: a fix.
pub const GNSS_FILE_FIX: f64 = 1.0;
/// Status column of a 6-column gnss file: an outage (the receiver reports no fix).
pub const GNSS_FILE_OUTAGE: f64 = 0.0;
/// Status column of a 6-column gnss file: no report at this frame (a receiver slower than the camera).
pub const GNSS_FILE_NO_REPORT: f64 = 2.0;

/// What a gnss file says about one frame besides `lat lon alt`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnssLine {
    /// False for status 2 (no report at this frame: no GNSS event).
    pub reported: bool,
    /// Stated 1-sigma (horizontal per axis, vertical) in metres of a fix; None in a 3-column
    /// file and without a fix.
    pub sigma: Option<[f64; 2]>,
}

/// Options of a KITTI folder source.
#[derive(Clone, Debug, Default)]
pub struct KittiOptions {
    /// Added to every IMU stamp (ns): simulates a delayed IMU stream, as `--imu-delay` of
    /// the MCAP converter.
    pub imu_delay_ns: i64,
    /// Use only the first N frames (and (N-1)*10+1 IMU samples); at least 2.
    pub max_frames: Option<usize>,
}

/// A loaded and validated KITTI sequence; images are read when their event is produced.
#[derive(Clone, Debug)]
pub struct KittiSource {
    pub root: PathBuf,
    pub name: String,
    /// Frame times (s) from times.txt.
    pub times: Vec<f64>,
    /// IMU rows (ax ay az wx wy wz), (frames-1)*10+1 of them.
    pub imu: Vec<[f64; 6]>,
    /// GNSS `lat lon alt` per frame (NaN rows: no fix), when gnss/XX.txt exists.
    pub gnss: Option<Vec<[f64; 3]>>,
    /// Per frame, with `gnss`: whether a report is due and the stated accuracy.
    pub gnss_lines: Option<Vec<GnssLine>>,
    pub image_paths: Vec<PathBuf>,
    pub imu_delay_ns: i64,
}

/// Seconds -> ns rounded half to even (as numpy's rint in the converter).
pub fn seconds_to_ns(t: f64) -> StampNs {
    (t * 1e9).round_ties_even() as i64
}

/// Time (s) of IMU sample `n` for frame times `times` (sample 10k + r at
/// t_k + (r (t_(k+1) - t_k)) / 10, evaluated in this order as the converter does).
pub fn imu_time(times: &[f64], n: usize) -> f64 {
    let Some(last) = times.len().checked_sub(1) else { return 0.0 };
    let k = (n / IMU_PER_FRAME).min(last);
    let r = n - k * IMU_PER_FRAME;
    let k1 = (k + 1).min(last);
    times[k] + (r as f64 * (times[k1] - times[k])) / IMU_PER_FRAME as f64
}

fn read_text(path: &Path, what: &str) -> InputResult<String> {
    if !path.exists() {
        return Err(InputError::kitti(path, None, format!("missing {what} file")));
    }
    super::require_regular_file(path).map_err(|e| InputError::io(path, e))?;
    std::fs::read_to_string(path).map_err(|e| InputError::io(path, e))
}

/// Whitespace-separated numbers, `columns` per line, like dap.data.kitti._read_table:
/// trailing blank lines tolerated, a blank line inside is an error, every value finite
/// except whole-NaN rows when `allow_nan_rows`.
fn read_table<const N: usize>(path: &Path, what: &str, allow_nan_rows: bool) -> InputResult<Vec<[f64; N]>> {
    let text = read_text(path, what)?;
    parse_rows(path, &text, what, |row| row.iter().all(|v| v.is_finite()) || (allow_nan_rows && row.iter().all(|v| v.is_nan())))
}

/// The rows of `text` (read from `path`): `N` numbers per line, trailing blank lines
/// tolerated, each row passing `accept` (else "non-finite value" naming the line).
fn parse_rows<const N: usize>(path: &Path, text: &str, what: &str, accept: impl Fn(&[f64; N]) -> bool) -> InputResult<Vec<[f64; N]>> {
    let mut lines: Vec<&str> = text.lines().collect();
    while lines.last().is_some_and(|l| l.trim().is_empty()) {
        lines.pop();
    }
    if lines.is_empty() {
        return Err(InputError::kitti(path, None, format!("empty {what} file")));
    }
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != N {
            return Err(InputError::kitti(path, Some(i + 1), format!("expected {N} numbers, found {}", fields.len())));
        }
        let mut row = [0.0; N];
        for (v, f) in row.iter_mut().zip(&fields) {
            *v = f
                .parse::<f64>()
                .map_err(|_| InputError::kitti(path, Some(i + 1), format!("not a number in {:?}", line.trim())))?;
        }
        if !accept(&row) {
            return Err(InputError::kitti(path, Some(i + 1), format!("non-finite value in {:?}", line.trim())));
        }
        out.push(row);
    }
    Ok(out)
}

/// gnss/XX.txt with 3 or 6 columns (module docs), validated like
/// `dap.data.kitti.read_gnss_file`.
fn read_gnss(path: &Path) -> InputResult<(Vec<[f64; 3]>, Vec<GnssLine>)> {
    let text = read_text(path, "gnss")?;
    let columns = text.lines().next().map_or(0, |l| l.split_whitespace().count());
    if columns != 6 {
        // 3 columns (the format before stated accuracies), or the 3-column reader's error
        let fixes = read_table::<3>(path, "gnss", true)?;
        let lines = vec![GnssLine { reported: true, sigma: None }; fixes.len()];
        return Ok((fixes, lines));
    }
    let rows = read_table_with_nan::<6>(path, &text, "gnss")?;
    let mut fixes = Vec::with_capacity(rows.len());
    let mut lines = Vec::with_capacity(rows.len());
    for (i, r) in rows.iter().enumerate() {
        let err = |detail: String| InputError::kitti(path, Some(i + 1), detail);
        let [lat, lon, alt, status, sh, sv] = *r;
        if status == GNSS_FILE_FIX {
            if ![lat, lon, alt].iter().all(|v| v.is_finite()) {
                return Err(err("non-finite coordinate in a fix (status 1)".into()));
            }
            if !(sh.is_finite() && sv.is_finite() && sh >= 0.0 && sv >= 0.0) {
                return Err(err(format!("stated accuracy [{sh}, {sv}] must be finite and >= 0")));
            }
            lines.push(GnssLine { reported: true, sigma: Some([sh, sv]) });
        } else if status == GNSS_FILE_OUTAGE || status == GNSS_FILE_NO_REPORT {
            if ![lat, lon, alt, sh, sv].iter().all(|v| v.is_nan()) {
                return Err(err(format!("a line with status {status} (no fix) must read nan in every other column")));
            }
            lines.push(GnssLine { reported: status == GNSS_FILE_OUTAGE, sigma: None });
        } else {
            return Err(err(format!("status {status} is not 1 (fix), 0 (outage) or 2 (no report)")));
        }
        fixes.push([lat, lon, alt]);
    }
    Ok((fixes, lines))
}

/// `N` numbers per line of `text` (already read from `path`), NaN allowed anywhere (the caller
/// checks where), infinities refused; trailing blank lines tolerated as in [`read_table`].
fn read_table_with_nan<const N: usize>(path: &Path, text: &str, what: &str) -> InputResult<Vec<[f64; N]>> {
    parse_rows(path, text, what, |row| !row.iter().any(|v| v.is_infinite()))
}

fn read_times(path: &Path) -> InputResult<Vec<f64>> {
    let times: Vec<f64> = read_table::<1>(path, "times", false)?.into_iter().map(|r| r[0]).collect();
    for i in 1..times.len() {
        if times[i] <= times[i - 1] {
            return Err(InputError::kitti(
                path,
                Some(i + 1),
                format!("times must be strictly increasing ({} after {} on line {i})", times[i], times[i - 1]),
            ));
        }
    }
    Ok(times)
}

fn read_imu(path: &Path) -> InputResult<Vec<[f64; 6]>> {
    if !path.exists() {
        return Err(InputError::kitti(path, None, "missing IMU file"));
    }
    super::require_regular_file(path).map_err(|e| InputError::io(path, e))?;
    let bytes = std::fs::read(path).map_err(|e| InputError::io(path, e))?;
    let m = mat::read_matrix(&bytes, IMU_KEY)
        .map_err(|e| InputError::kitti(path, None, format!("not a readable MATLAB file ({e})")))?;
    if m.cols != 6 {
        return Err(InputError::kitti(path, None, format!("{IMU_KEY} has shape ({}, {}), expected (M, 6)", m.rows, m.cols)));
    }
    let mut rows = Vec::with_capacity(m.rows);
    let mut bad = 0usize;
    let mut first_bad: Option<(usize, usize, f64)> = None;
    for (r, chunk) in m.data.chunks_exact(6).enumerate() {
        let mut row = [0.0; 6];
        row.copy_from_slice(chunk);
        for (c, v) in row.iter().enumerate() {
            if !v.is_finite() {
                bad += 1;
                first_bad.get_or_insert((r, c, *v));
            }
        }
        rows.push(row);
    }
    if let Some((r, c, v)) = first_bad {
        return Err(InputError::kitti(
            path,
            None,
            format!("non-finite IMU value {v} at row {} (channel {}), {bad} bad value(s) in total", r + 1, IMU_CHANNELS[c]),
        ));
    }
    Ok(rows)
}

fn image_paths(dir: &Path, frames: usize) -> InputResult<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(InputError::kitti(dir, None, "missing image directory"));
    }
    let paths: Vec<PathBuf> = (0..frames).map(|i| dir.join(format!("{i:06}.png"))).collect();
    for p in &paths {
        if !p.is_file() {
            return Err(InputError::kitti(p, None, format!("missing image (sequence has {frames} frames)")));
        }
    }
    let found = std::fs::read_dir(dir)
        .map_err(|e| InputError::io(dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
        .count();
    if found != frames {
        return Err(InputError::kitti(dir, None, format!("{found} images but {frames} frames in times.txt")));
    }
    Ok(paths)
}

impl KittiSource {
    /// Load sequence `name` of data root `root` (validating times, IMU, GNSS and images).
    pub fn open(root: &Path, name: &str, options: &KittiOptions) -> InputResult<Self> {
        let seq_dir = root.join("sequences").join(name);
        let t_path = seq_dir.join("times.txt");
        let mut times = read_times(&t_path)?;
        let i_path = root.join("imus").join(format!("{name}.mat"));
        let mut imu = read_imu(&i_path)?;
        let expected = (times.len() - 1) * IMU_PER_FRAME + 1;
        if imu.len() != expected {
            return Err(InputError::kitti(
                &i_path,
                None,
                format!("{} IMU rows, expected (frames-1)*10+1 = {expected} for {} frames", imu.len(), times.len()),
            ));
        }
        let g_path = root.join("gnss").join(format!("{name}.txt"));
        let mut gnss = None;
        let mut gnss_lines = None;
        if g_path.is_file() {
            let (fixes, lines) = read_gnss(&g_path)?;
            if fixes.len() != times.len() {
                return Err(InputError::kitti(
                    &g_path,
                    None,
                    format!("{} GNSS fixes but {} frames in {}", fixes.len(), times.len(), t_path.display()),
                ));
            }
            gnss = Some(fixes);
            gnss_lines = Some(lines);
        }
        let mut images = image_paths(&seq_dir.join("image_2"), times.len())?;
        if let Some(n) = options.max_frames {
            if n < 2 {
                return Err(InputError::kitti(&seq_dir, None, format!("max_frames must be at least 2, got {n}")));
            }
            let n = n.min(times.len());
            times.truncate(n);
            imu.truncate((n - 1) * IMU_PER_FRAME + 1);
            images.truncate(n);
            if let Some(g) = gnss.as_mut() {
                g.truncate(n);
            }
            if let Some(g) = gnss_lines.as_mut() {
                g.truncate(n);
            }
        }
        Ok(KittiSource {
            root: root.to_path_buf(),
            name: name.to_string(),
            times,
            imu,
            gnss,
            gnss_lines,
            image_paths: images,
            imu_delay_ns: options.imu_delay_ns,
        })
    }

    /// Load from a sequence directory `ROOT/sequences/XX` (ROOT = two levels up).
    pub fn open_sequence_dir(dir: &Path, options: &KittiOptions) -> InputResult<Self> {
        let name = dir.file_name().and_then(|n| n.to_str()).map(str::to_string);
        let parent = dir.parent();
        let root = parent.and_then(|p| p.parent());
        match (name, parent, root) {
            (Some(name), Some(p), Some(root)) if p.file_name().is_some_and(|n| n == "sequences") => {
                Self::open(root, &name, options)
            }
            _ => Err(InputError::kitti(
                dir,
                None,
                "not a KITTI sequence directory (expected ROOT/sequences/XX holding times.txt and image_2/)",
            )),
        }
    }

    pub fn num_frames(&self) -> usize {
        self.times.len()
    }

    /// Stamp (ns) of frame k (image and GNSS fix).
    pub fn frame_stamp_ns(&self, k: usize) -> StampNs {
        self.times.get(k).map(|&t| seconds_to_ns(t)).unwrap_or(0)
    }

    /// Stamp (ns) of IMU sample n, delay included.
    pub fn imu_stamp_ns(&self, n: usize) -> StampNs {
        seconds_to_ns(imu_time(&self.times, n)) + self.imu_delay_ns
    }

    pub fn describe(&self) -> String {
        format!(
            "KITTI sequence {} in {} ({} frames, {} IMU samples, {})",
            self.name,
            self.root.display(),
            self.times.len(),
            self.imu.len(),
            if self.gnss.is_some() { "GNSS" } else { "no GNSS" }
        )
    }

    /// The events in stamp order (ties: IMU, GNSS, image); images are read from disk as
    /// their event is produced. Stops after the first error.
    pub fn events(&self) -> KittiEvents<'_> {
        KittiEvents { src: self, next_imu: 0, next_frame: 0, gnss_done: false, failed: false }
    }
}

/// Iterator over a [`KittiSource`]'s events.
pub struct KittiEvents<'a> {
    src: &'a KittiSource,
    next_imu: usize,
    next_frame: usize,
    /// GNSS of `next_frame` already yielded.
    gnss_done: bool,
    failed: bool,
}

impl Iterator for KittiEvents<'_> {
    type Item = InputResult<Event>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let s = self.src;
        let imu_stamp = (self.next_imu < s.imu.len()).then(|| s.imu_stamp_ns(self.next_imu));
        let frame_stamp = (self.next_frame < s.times.len()).then(|| s.frame_stamp_ns(self.next_frame));
        let take_imu = match (imu_stamp, frame_stamp) {
            (None, None) => return None,
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (Some(a), Some(b)) => a <= b,
        };
        if take_imu {
            let row = s.imu[self.next_imu];
            self.next_imu += 1;
            return Some(Ok(Event::Imu {
                stamp_ns: imu_stamp.unwrap_or_default(),
                accel: [row[0], row[1], row[2]],
                gyro: [row[3], row[4], row[5]],
            }));
        }
        let k = self.next_frame;
        let stamp_ns = frame_stamp.unwrap_or_default();
        if let (Some(g), false) = (&s.gnss, self.gnss_done) {
            self.gnss_done = true;
            let line = s.gnss_lines.as_ref().and_then(|l| l.get(k)).copied();
            let reported = line.is_none_or(|l| l.reported);
            if let (Some(&[lat, lon, alt]), true) = (g.get(k), reported) {
                let outage = !(lat.is_finite() && lon.is_finite() && alt.is_finite());
                let status = if outage { GNSS_STATUS_NO_FIX } else { GNSS_STATUS_FIX };
                let covariance = line.and_then(|l| l.sigma).filter(|_| !outage).map(|[h, v]| GnssCovariance::diagonal(h, v));
                return Some(Ok(Event::Gnss { stamp_ns, lat, lon, alt, status, covariance }));
            }
        }
        self.next_frame += 1;
        self.gnss_done = false;
        let path = &s.image_paths[k];
        match super::require_regular_file(path).and_then(|()| std::fs::read(path)) {
            Ok(data) => Some(Ok(Event::Image { stamp_ns, width: 0, height: 0, encoding: ImageEncoding::Png, step: 0, data })),
            Err(e) => {
                self.failed = true;
                Some(Err(InputError::io(path, e)))
            }
        }
    }
}
