//! WGS84 geodetic coordinates, ECEF and local ENU frames.
//!
//! A geo-referenced environment's world frame is ENU (x east, y north, z up) at its geodetic origin;
//! [`EnuFrame`] converts between that frame and WGS84 latitude, longitude and ellipsoidal height.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis, metres.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS84 first eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A WGS84 position: latitude and longitude in degrees, ellipsoidal height in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Latitude, degrees north.
    pub lat: f64,
    /// Longitude, degrees east.
    pub lon: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub height: f64,
}

impl Geodetic {
    /// Earth-centred, earth-fixed coordinates (metres).
    pub fn to_ecef(&self) -> Vector3<f64> {
        let (lat, lon) = (self.lat.to_radians(), self.lon.to_radians());
        let n = WGS84_A / (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
        Vector3::new(
            (n + self.height) * lat.cos() * lon.cos(),
            (n + self.height) * lat.cos() * lon.sin(),
            (n * (1.0 - WGS84_E2) + self.height) * lat.sin(),
        )
    }

    /// From ECEF coordinates, by fixed-point iteration on latitude (converges to < 1e-12 rad in a
    /// handful of steps anywhere outside the Earth's core).
    pub fn from_ecef(p: &Vector3<f64>) -> Self {
        let lon = p.y.atan2(p.x);
        let rho = (p.x * p.x + p.y * p.y).sqrt();
        let mut lat = p.z.atan2(rho * (1.0 - WGS84_E2));
        let mut height = 0.0;
        for _ in 0..20 {
            let n = WGS84_A / (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
            // Accurate at every latitude, poles included (no division by cos(lat)).
            height = rho * lat.cos() + p.z * lat.sin()
                - WGS84_A * (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
            let next = p.z.atan2(rho * (1.0 - WGS84_E2 * n / (n + height)));
            let done = (next - lat).abs() < 1e-14;
            lat = next;
            if done {
                break;
            }
        }
        Self {
            lat: lat.to_degrees(),
            lon: lon.to_degrees(),
            height,
        }
    }

    /// Whether latitude, longitude and height are finite and in range.
    pub fn is_valid(&self) -> bool {
        self.lat.is_finite()
            && self.lon.is_finite()
            && self.height.is_finite()
            && (-90.0..=90.0).contains(&self.lat)
            && (-180.0..=360.0).contains(&self.lon)
    }
}

/// A local east-north-up frame at a geodetic origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnuFrame {
    origin: Geodetic,
    origin_ecef: Vector3<f64>,
    /// Rows: east, north, up unit vectors in ECEF.
    ecef_to_enu: Matrix3<f64>,
}

impl EnuFrame {
    /// The ENU frame at `origin`.
    pub fn new(origin: Geodetic) -> Self {
        let (lat, lon) = (origin.lat.to_radians(), origin.lon.to_radians());
        let (sl, cl, so, co) = (lat.sin(), lat.cos(), lon.sin(), lon.cos());
        let ecef_to_enu = Matrix3::new(
            -so,
            co,
            0.0, //
            -sl * co,
            -sl * so,
            cl, //
            cl * co,
            cl * so,
            sl,
        );
        Self {
            origin,
            origin_ecef: origin.to_ecef(),
            ecef_to_enu,
        }
    }

    /// The frame's origin.
    pub fn origin(&self) -> Geodetic {
        self.origin
    }

    /// ENU coordinates (metres) of a geodetic position.
    pub fn to_enu(&self, g: &Geodetic) -> Vector3<f64> {
        self.ecef_to_enu * (g.to_ecef() - self.origin_ecef)
    }

    /// The geodetic position of ENU coordinates (metres).
    pub fn to_geodetic(&self, enu: &Vector3<f64>) -> Geodetic {
        Geodetic::from_ecef(&(self.ecef_to_enu.transpose() * enu + self.origin_ecef))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ecef_of_known_points() {
        let equator = Geodetic {
            lat: 0.0,
            lon: 0.0,
            height: 0.0,
        }
        .to_ecef();
        assert_relative_eq!(equator, Vector3::new(WGS84_A, 0.0, 0.0), epsilon = 1e-6);
        let b = WGS84_A * (1.0 - WGS84_F);
        let pole = Geodetic {
            lat: 90.0,
            lon: 0.0,
            height: 100.0,
        }
        .to_ecef();
        assert_relative_eq!(pole, Vector3::new(0.0, 0.0, b + 100.0), epsilon = 1e-6);
        let east = Geodetic {
            lat: 0.0,
            lon: 90.0,
            height: 10.0,
        }
        .to_ecef();
        assert_relative_eq!(east, Vector3::new(0.0, WGS84_A + 10.0, 0.0), epsilon = 1e-6);
    }

    #[test]
    fn ecef_round_trip() {
        for &(lat, lon, h) in &[
            (48.137, 11.575, 519.0),
            (-33.86, 151.21, 30.0),
            (89.9, -45.0, 1000.0),
            (0.0, 180.0, -50.0),
            (60.0, 10.0, 12_000.0),
        ] {
            let g = Geodetic {
                lat,
                lon,
                height: h,
            };
            let back = Geodetic::from_ecef(&g.to_ecef());
            assert_relative_eq!(back.lat, lat, epsilon = 1e-10);
            assert_relative_eq!(back.lon, lon, epsilon = 1e-10);
            assert_relative_eq!(back.height, h, epsilon = 1e-6);
        }
    }

    #[test]
    fn enu_axes_and_round_trip() {
        let origin = Geodetic {
            lat: 49.0,
            lon: 8.4,
            height: 115.0,
        };
        let frame = EnuFrame::new(origin);
        // Straight up: only z changes.
        let up = frame.to_enu(&Geodetic {
            height: 215.0,
            ..origin
        });
        assert_relative_eq!(up, Vector3::new(0.0, 0.0, 100.0), epsilon = 1e-6);
        // A small step north: y grows by (meridian radius + height) times the angle.
        let dlat = 0.001_f64;
        let lat = origin.lat.to_radians();
        let m = WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * lat.sin().powi(2)).powf(1.5);
        let north = frame.to_enu(&Geodetic {
            lat: origin.lat + dlat,
            ..origin
        });
        assert_relative_eq!(
            north.y,
            (m + origin.height) * dlat.to_radians(),
            epsilon = 1e-4
        );
        assert!(north.x.abs() < 1e-6);
        // East: positive x.
        assert!(
            frame
                .to_enu(&Geodetic {
                    lon: origin.lon + 0.001,
                    ..origin
                })
                .x
                > 70.0
        );
        let p = Vector3::new(123.4, -56.7, 89.0);
        assert_relative_eq!(frame.to_enu(&frame.to_geodetic(&p)), p, epsilon = 1e-6);
    }
}
