//! Telemetry to the common local frame: GLOBAL_POSITION_INT (1e-7 deg) to NED metres around the
//! swarm origin with `map_3d::geodetic2ned` (WGS-84), and ATTITUDE yaw (wrapped to (-pi, pi])
//! to a continuous heading, since the controller's heading states are continuous
//! (docs/frames-and-units.md; spec "Frames, signs, units").

use std::f64::consts::{PI, TAU};

/// The local frame's origin on WGS-84.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
}

impl Origin {
    /// North and east of `(lat_e7, lon_e7)` (GLOBAL_POSITION_INT units), metres. Altitude is
    /// taken equal to the origin's: a boat is on the water.
    #[must_use]
    pub fn ned_m(&self, lat_e7: i32, lon_e7: i32) -> [f64; 2] {
        let lat = f64::from(lat_e7) * 1e-7;
        let lon = f64::from(lon_e7) * 1e-7;
        let (n, e, _d) = map_3d::geodetic2ned(
            lat.to_radians(),
            lon.to_radians(),
            0.0,
            self.lat_deg.to_radians(),
            self.lon_deg.to_radians(),
            0.0,
            map_3d::Ellipsoid::WGS84,
        );
        [n, e]
    }
}

/// Wrap an angle to (-pi, pi].
#[must_use]
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// Unwraps a heading measured in (-pi, pi] into a continuous one.
#[derive(Debug, Clone, Copy, Default)]
pub struct Unwrap {
    last: Option<f64>,
}

impl Unwrap {
    /// The continuous heading closest to the previous one that equals `yaw_rad` modulo 2 pi.
    pub fn next(&mut self, yaw_rad: f64) -> f64 {
        let out = match self.last {
            None => wrap_pi(yaw_rad),
            Some(prev) => prev + wrap_pi(yaw_rad - prev),
        };
        self.last = Some(out);
        out
    }

    /// Forget the history (reboot): the next heading starts in (-pi, pi] again.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Start from `heading_rad`'s branch.
    pub fn seed(&mut self, heading_rad: f64) {
        self.last = Some(heading_rad);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_microdegree_north_is_eleven_centimetres() {
        let o = Origin {
            lat_deg: -35.363262,
            lon_deg: 149.165237,
        };
        let lat0 = (o.lat_deg * 1e7).round() as i32;
        let lon0 = (o.lon_deg * 1e7).round() as i32;
        let [n, e] = o.ned_m(lat0 + 10, lon0);
        assert!((n - 0.1109).abs() < 2e-3, "n = {n}");
        assert!(e.abs() < 0.01);
        let [n, e] = o.ned_m(lat0, lon0 + 10);
        assert!(n.abs() < 0.01);
        assert!((e - 0.0908).abs() < 2e-3, "e = {e}");
    }

    #[test]
    fn unwrap_crosses_pi() {
        let mut u = Unwrap::default();
        let mut h = 0.0;
        for k in 0..200 {
            let truth = f64::from(k) * 0.05;
            h = u.next(wrap_pi(truth));
            assert!((h - truth).abs() < 1e-9);
        }
        assert!(h > 9.0);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
    }
}
