//! GNSS for the stream engine: KITTI's Mercator projection (as `dap.geometry`), the fix
//! buffer, positions at camera stamps and the per-pair model input of `dap.data.windows`.
//!
//! - Metres: `mx = s er lon`, `my = s er ln(tan((90 + lat) / 2))` (degrees to radians),
//!   er = 6378137 m, s = cos(lat0), with lat0 and the origin the first valid fix the stream
//!   delivers; ENU = (mx, my, alt) minus the origin's. For a converter recording (one fix per
//!   frame) that is the trainer's `gnss_enu` exactly.
//! - Position at a camera stamp t: a fix within [`GRID_SNAP_NS`] of t is used as it is (an
//!   outage there is an outage); otherwise the last fix before t and the first after it are
//!   interpolated linearly when both are valid and at most `max_interval` apart. Anything
//!   else (an outage on either side, a silence longer than `max_interval`, no fix after t
//!   yet) is an outage.
//! - Pair k: `(dx, dy, dz, |d|)` of position(k+1) - position(k) in f64, then f32; zeros and
//!   `valid = false` when either position is an outage (what the trainer feeds the model).
//! - Stated accuracy: each fix keeps the covariance its event stated (checked by the engine
//!   before the fix is pushed); [`GnssBuffer::accuracy_at`] gives it at a camera stamp the
//!   way [`GnssBuffer::at`] gives the position: the fix's own, or between two fixes their
//!   covariances interpolated with the position's weights; None where either fix states
//!   none or the position is an outage. The model does not read it (yet).

use super::buffers::{Refused, Stamped, StampedBuffer, GRID_SNAP_NS};
use crate::input::{GnssCovariance, COVARIANCE_TYPE_APPROXIMATED};

/// The Earth radius of KITTI's devkit (m).
pub const EARTH_RADIUS_M: f64 = 6378137.0;

/// KITTI devkit: scale = cos(lat0).
pub fn mercator_scale(lat0_deg: f64) -> f64 {
    lat0_deg.to_radians().cos()
}

/// KITTI devkit latlonToMercator: degrees -> metres (east, north).
pub fn latlon_to_mercator(lat_deg: f64, lon_deg: f64, scale: f64) -> (f64, f64) {
    let mx = scale * lon_deg.to_radians() * EARTH_RADIUS_M;
    let my = scale * EARTH_RADIUS_M * ((90.0 + lat_deg).to_radians() / 2.0).tan().ln();
    (mx, my)
}

/// Fixed origin and scale: degrees -> ENU metres relative to the origin fix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mercator {
    pub scale: f64,
    /// (mx, my, alt) of the origin fix.
    pub origin: [f64; 3],
}

impl Mercator {
    pub fn new(lat0: f64, lon0: f64, alt0: f64) -> Self {
        let scale = mercator_scale(lat0);
        let (mx, my) = latlon_to_mercator(lat0, lon0, scale);
        Self { scale, origin: [mx, my, alt0] }
    }

    pub fn enu(&self, lat: f64, lon: f64, alt: f64) -> [f64; 3] {
        let (mx, my) = latlon_to_mercator(lat, lon, self.scale);
        [mx - self.origin[0], my - self.origin[1], alt - self.origin[2]]
    }
}

/// One fix: stamp (relative ns) and ENU metres, None for an outage; the stated position
/// covariance (ENU, m^2) when the fix has one (never for an outage).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnssFix {
    pub stamp: i64,
    pub enu: Option<[f64; 3]>,
    pub accuracy: Option<GnssCovariance>,
}

impl Stamped for GnssFix {
    fn stamp(&self) -> i64 {
        self.stamp
    }
}

/// What [`GnssBuffer::push`] did with a fix.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GnssPush {
    Accepted,
    Duplicate,
    OutOfOrder,
}

/// How a position at a camera stamp was found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GnssAt {
    /// A fix at the stamp.
    Fix([f64; 3]),
    /// Interpolated between the fixes around the stamp.
    Interpolated([f64; 3]),
    /// No usable position.
    Outage,
}

impl GnssAt {
    pub fn position(self) -> Option<[f64; 3]> {
        match self {
            GnssAt::Fix(p) | GnssAt::Interpolated(p) => Some(p),
            GnssAt::Outage => None,
        }
    }
}

/// GNSS fixes in stamp order; converts to ENU as they arrive (the first valid fix sets the
/// projection).
#[derive(Clone, Debug)]
pub struct GnssBuffer {
    fixes: StampedBuffer<GnssFix>,
    projection: Option<Mercator>,
    max_interval_ns: i64,
}

impl GnssBuffer {
    pub fn new(max_interval_ns: i64) -> Self {
        Self { fixes: StampedBuffer::new(), projection: None, max_interval_ns }
    }

    pub fn projection(&self) -> Option<Mercator> {
        self.projection
    }

    pub fn len(&self) -> usize {
        self.fixes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.fixes.is_empty()
    }

    pub fn peak(&self) -> usize {
        self.fixes.peak()
    }

    pub fn newest_stamp(&self) -> Option<i64> {
        self.fixes.newest_stamp()
    }

    /// Add a fix; `outage` for NO_FIX status or non-finite coordinates.
    pub fn push(&mut self, stamp: i64, lat: f64, lon: f64, alt: f64, outage: bool) -> GnssPush {
        self.push_with_accuracy(stamp, lat, lon, alt, outage, None)
    }

    /// [`push`](Self::push) with the fix's stated covariance (already checked; dropped for an
    /// outage).
    pub fn push_with_accuracy(
        &mut self,
        stamp: i64,
        lat: f64,
        lon: f64,
        alt: f64,
        outage: bool,
        accuracy: Option<GnssCovariance>,
    ) -> GnssPush {
        // checked before the fix can set the projection
        match self.fixes.check(stamp) {
            Err(Refused::Duplicate) => return GnssPush::Duplicate,
            Err(Refused::OutOfOrder) => return GnssPush::OutOfOrder,
            Ok(()) => {}
        }
        let usable = !outage && lat.is_finite() && lon.is_finite() && alt.is_finite();
        let enu = if usable {
            let proj = *self.projection.get_or_insert_with(|| Mercator::new(lat, lon, alt));
            Some(proj.enu(lat, lon, alt))
        } else {
            None
        };
        let accuracy = accuracy.filter(|_| enu.is_some());
        match self.fixes.push(GnssFix { stamp, enu, accuracy }) {
            Ok(()) => GnssPush::Accepted,
            Err(Refused::Duplicate) => GnssPush::Duplicate,
            Err(Refused::OutOfOrder) => GnssPush::OutOfOrder,
        }
    }

    /// Keep the last fix at or before `t` and everything after.
    pub fn prune_before(&mut self, t: i64) {
        self.fixes.prune_before(t);
    }

    /// Keep at most the newest `max` fixes (at least 2); returns how many were dropped.
    pub fn cap_len(&mut self, max: usize) -> usize {
        self.fixes.cap_len(max)
    }

    /// Drop fixes older than `keep_ns` before the newest (bounded without camera frames).
    pub fn prune_older_than(&mut self, keep_ns: i64) {
        self.fixes.prune_older_than(keep_ns);
    }

    /// Position at camera stamp `t` (relative ns), see the module docs.
    pub fn at(&self, t: i64) -> GnssAt {
        let tf = t as f64;
        let i = self.fixes.partition_point(|f| (f.stamp as f64) < tf - GRID_SNAP_NS);
        if let Some(f) = self.fixes.get(i) {
            if (f.stamp as f64) <= tf + GRID_SNAP_NS {
                return f.enu.map_or(GnssAt::Outage, GnssAt::Fix);
            }
        }
        let (Some(b), Some(a)) = (self.fixes.get(i), i.checked_sub(1).and_then(|j| self.fixes.get(j))) else {
            return GnssAt::Outage;
        };
        match (a.enu, b.enu) {
            (Some(pa), Some(pb)) if b.stamp - a.stamp <= self.max_interval_ns => {
                let w = (tf - a.stamp as f64) / (b.stamp - a.stamp) as f64;
                GnssAt::Interpolated([0, 1, 2].map(|c| pa[c] + (pb[c] - pa[c]) * w))
            }
            _ => GnssAt::Outage,
        }
    }
}

impl GnssBuffer {
    /// Stated covariance of the position at camera stamp `t` (module docs): None when
    /// [`at`](Self::at) gives an outage there or a fix involved states none.
    pub fn accuracy_at(&self, t: i64) -> Option<GnssCovariance> {
        let tf = t as f64;
        let i = self.fixes.partition_point(|f| (f.stamp as f64) < tf - GRID_SNAP_NS);
        if let Some(f) = self.fixes.get(i) {
            if (f.stamp as f64) <= tf + GRID_SNAP_NS {
                return f.accuracy;
            }
        }
        let b = self.fixes.get(i)?;
        let a = self.fixes.get(i.checked_sub(1)?)?;
        if a.enu.is_none() || b.enu.is_none() || b.stamp - a.stamp > self.max_interval_ns {
            return None;
        }
        let (ca, cb) = (a.accuracy?, b.accuracy?);
        let w = (tf - a.stamp as f64) / (b.stamp - a.stamp) as f64;
        let mut covariance = [0.0; 9];
        for (c, (x, y)) in covariance.iter_mut().zip(ca.covariance.iter().zip(&cb.covariance)) {
            *c = x + (y - x) * w;
        }
        let same = ca.covariance_type == cb.covariance_type;
        Some(GnssCovariance { covariance, covariance_type: if same { ca.covariance_type } else { COVARIANCE_TYPE_APPROXIMATED } })
    }
}

/// `dap.data.windows._gnss_pairs` for one pair: ((dx, dy, dz, norm) as f32, valid).
pub fn pair_feature(a: Option<[f64; 3]>, b: Option<[f64; 3]>) -> ([f32; 4], bool) {
    match (a, b) {
        (Some(a), Some(b)) => {
            let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            if !d.iter().all(|v| v.is_finite()) {
                return ([0.0; 4], false);
            }
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            ([d[0] as f32, d[1] as f32, d[2] as f32, norm as f32], true)
        }
        _ => ([0.0; 4], false),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mercator_matches_python() {
        // dap.geometry.latlon_to_mercator(49.011, 8.416, cos(49.011)), computed with numpy
        let s = mercator_scale(49.011);
        assert!((s - 0.655_914_123_062_869_9).abs() < 1e-12, "{s}");
        let (mx, my) = latlon_to_mercator(49.011, 8.416, s);
        assert!((mx - 614_502.876_360_127_8).abs() < 1e-6, "{mx}");
        assert!((my - 4_116_994.587_744_614_6).abs() < 1e-5, "{my}");
        let m = Mercator::new(49.011, 8.416, 112.0);
        assert_eq!(m.enu(49.011, 8.416, 112.0), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn positions_and_outages() {
        let m = Mercator::new(49.0, 8.4, 100.0);
        let mut b = GnssBuffer::new(1_000_000_000);
        assert_eq!(b.at(0), GnssAt::Outage);
        // fixes 100 ms apart; the one at 200 ms is an outage
        let fix = |k: i64| (49.0 + 1e-5 * k as f64, 8.4 + 2e-5 * k as f64, 100.0 + 0.1 * k as f64);
        for k in 0..5 {
            let (la, lo, al) = fix(k);
            assert_eq!(b.push(k * 100_000_000, la, lo, al, k == 2), GnssPush::Accepted);
        }
        assert_eq!(b.push(400_000_000, 0.0, 0.0, 0.0, false), GnssPush::Duplicate);
        assert_eq!(b.push(300_000_000, 0.0, 0.0, 0.0, false), GnssPush::OutOfOrder);
        let (la, lo, al) = fix(1);
        assert_eq!(b.at(100_000_000), GnssAt::Fix(m.enu(la, lo, al)));
        assert_eq!(b.at(100_000_500), GnssAt::Fix(m.enu(la, lo, al)));
        assert_eq!(b.at(200_000_000), GnssAt::Outage);
        // between 1 and 2 (outage) -> outage; between 3 and 4 -> interpolated
        assert_eq!(b.at(150_000_000), GnssAt::Outage);
        let p3 = { let (la, lo, al) = fix(3); m.enu(la, lo, al) };
        let p4 = { let (la, lo, al) = fix(4); m.enu(la, lo, al) };
        match b.at(325_000_000) {
            GnssAt::Interpolated(p) => {
                for c in 0..3 {
                    assert!((p[c] - (0.75 * p3[c] + 0.25 * p4[c])).abs() < 1e-9);
                }
            }
            other => panic!("{other:?}"),
        }
        // after the newest fix: nothing to interpolate with yet
        assert_eq!(b.at(450_000_000), GnssAt::Outage);
        // fixes too far apart
        let mut sparse = GnssBuffer::new(1_000_000_000);
        sparse.push(0, 49.0, 8.4, 0.0, false);
        sparse.push(1_500_000_000, 49.0, 8.4, 0.0, false);
        assert_eq!(sparse.at(700_000_000), GnssAt::Outage);
        b.prune_before(350_000_000);
        assert_eq!(b.len(), 2);
    }

    #[test]
    fn accuracy_follows_the_fixes() {
        let mut b = GnssBuffer::new(1_000_000_000);
        let c1 = GnssCovariance::diagonal(1.0, 2.0);
        let c3 = GnssCovariance::diagonal(3.0, 4.0);
        assert_eq!(b.push_with_accuracy(0, 49.0, 8.4, 100.0, false, Some(c1)), GnssPush::Accepted);
        b.push_with_accuracy(100_000_000, 49.00001, 8.4, 100.0, false, Some(c3));
        b.push_with_accuracy(200_000_000, f64::NAN, f64::NAN, f64::NAN, true, Some(c3));
        b.push(300_000_000, 49.00003, 8.4, 100.0, false);
        b.push_with_accuracy(400_000_000, 49.00004, 8.4, 100.0, false, Some(c1));
        assert_eq!(b.accuracy_at(0), Some(c1));
        assert_eq!(b.accuracy_at(100_000_300), Some(c3));
        // between two stated fixes: the covariances interpolated like the position
        let mid = b.accuracy_at(25_000_000).expect("interpolated");
        assert_eq!(mid.variances(), [3.0, 3.0, 7.0]);
        assert_eq!(mid.covariance_type, crate::input::COVARIANCE_TYPE_DIAGONAL_KNOWN);
        // an outage states nothing, nor does a fix without a covariance, nor what it touches
        assert_eq!(b.accuracy_at(200_000_000), None);
        assert_eq!(b.accuracy_at(150_000_000), None);
        assert_eq!(b.accuracy_at(300_000_000), None);
        assert_eq!(b.accuracy_at(350_000_000), None);
        assert_eq!(b.accuracy_at(450_000_000), None);
        assert!((c3.sigma_h() - 3.0).abs() < 1e-12 && (c3.sigma_v() - 4.0).abs() < 1e-12);
    }

    #[test]
    fn pair_features() {
        let (f, ok) = pair_feature(Some([1.0, 2.0, 3.0]), Some([4.0, 6.0, 3.0]));
        assert!(ok);
        assert_eq!(f, [3.0, 4.0, 0.0, 5.0]);
        assert_eq!(pair_feature(None, Some([0.0; 3])), ([0.0; 4], false));
        assert_eq!(pair_feature(Some([0.0; 3]), None), ([0.0; 4], false));
    }
}
