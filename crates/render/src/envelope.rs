//! The default sampler of rendered training views: renders **where the real training set has no
//! coverage**, inside a flight envelope derived from the training poses and the mesh (the paper's
//! "higher altitude, oblique views").
//!
//! [`Envelope::derive`] measures the training flight in a z-up world (DESIGN §3): each camera's
//! altitude above the surface under it (a ray cast straight down onto the mesh), its tilt (angle of
//! the optical axis from nadir: 0° looking straight down, 90° horizontal) and its heading (azimuth
//! of the image's "forward" direction, defined for nadir and horizontal views alike). It then
//! widens that envelope by amounts relative to the scene's own size, never by a constant in metres:
//!
//! - **altitude**: from 0.4 × the lowest training altitude (closer views) up to 90 % of the mesh's
//!   height when the mesh is taller than the flight (an atrium, a hall: stay under its top), or else
//!   (an open scene: a plane, terrain) to the highest training altitude plus half the mesh's
//!   horizontal extent;
//! - **tilt**: the training range widened by [`EnvelopeConfig::tilt_margin_deg`] on both sides
//!   (clamped to 0°–90°, or the training maximum when it looks up), so a nadir flight gets oblique
//!   views and a horizontal flight gets views looking down;
//! - **heading**: the heading of the training camera nearest to where the view looks (aimed views)
//!   or stands, plus up to ±[`EnvelopeConfig::heading_spread_deg`], so headings stay within the
//!   training heading spread plus a margin and follow how the survey looked at each place (a flight
//!   that looks outwards from its laps gets renders looking outwards, not every way);
//! - **footprint**: the training cameras' horizontal bounding box grown by a quarter of the mesh's
//!   extent or by how far the highest, most oblique view reaches sideways, whichever is more
//!   (views from outside an enclosing mesh see its back faces and are rejected);
//! - **aim**: every other candidate tilted less than [`AIM_TILT_DEG`] is aimed at a random point of
//!   the training cameras' bounding box grown by a quarter of the mesh's extent (its camera stands
//!   back from that point by `altitude · tan(tilt)` along its heading), so that it looks at the
//!   ground the training flight overflew instead of past it; the others stand anywhere in the
//!   footprint (what finds views of upright surfaces, a facade seen from the side).
//!
//! Every range can be set explicitly. A view is kept when its camera is above the surface under it
//! (beyond the mesh's outline, above the mesh's lowest level) and enough of its pixels see the
//! **front** of the mesh (so a camera under a plane or inside a closed object, which sees back
//! faces, is rejected): [`EnvelopeConfig::min_coverage`], by default half the image or, when the
//! training views themselves see less, 80 % of what the least covered tenth of them see.

use std::fmt;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use squeezepose_geom::{Camera, Pose};

use crate::RenderError;
use crate::raster::{RenderOptions, Renderer};
use crate::scene::Scene;

/// Settings of the envelope sampler; `None` ranges are derived by [`Envelope::derive`].
#[derive(Clone, Debug, PartialEq)]
pub struct EnvelopeConfig {
    /// Altitude above the surface under the camera, metres (`--altitude`).
    pub altitude: Option<(f64, f64)>,
    /// Tilt of the optical axis from nadir, degrees (`--tilt`; 0 nadir, 90 horizontal).
    pub tilt_deg: Option<(f64, f64)>,
    /// How far the default tilt range reaches beyond the training flight's, degrees.
    pub tilt_margin_deg: f64,
    /// Largest heading offset from the heading of the training camera nearest to a view, degrees
    /// (`--heading-spread`; 180 allows every heading).
    pub heading_spread_deg: f64,
    /// Horizontal camera positions `(x range, y range)`; default: the training footprint grown by
    /// a quarter of the mesh's extent, inside the mesh's bounds.
    pub footprint: Option<((f64, f64), (f64, f64))>,
    /// Least share of the image that must see the front of the mesh (default: see the module
    /// docs).
    pub min_coverage: Option<f64>,
    /// Width in pixels of the low-resolution render used to measure coverage.
    pub coverage_width: u32,
    /// Attempts per accepted view before giving up.
    pub max_attempts: usize,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            altitude: None,
            tilt_deg: None,
            tilt_margin_deg: 50.0,
            heading_spread_deg: 45.0,
            footprint: None,
            min_coverage: None,
            coverage_width: 64,
            max_attempts: 400,
        }
    }
}

/// Ranges of one flight (the training flight's, measured).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightRanges {
    /// Altitude above the surface, metres.
    pub altitude: (f64, f64),
    /// Tilt from nadir, degrees.
    pub tilt_deg: (f64, f64),
    /// Half-width of the smallest arc holding every heading, degrees (180: all round).
    pub heading_half_spread_deg: f64,
    /// Centre of that arc, degrees (0 = +x, counter-clockwise).
    pub heading_centre_deg: f64,
}

/// The resolved envelope rendered views are drawn in.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope {
    /// What the training flight covers.
    pub training: FlightRanges,
    /// Altitude above the surface of rendered views, metres.
    pub altitude: (f64, f64),
    /// Tilt from nadir of rendered views, degrees.
    pub tilt_deg: (f64, f64),
    /// Largest heading offset from the heading of the training camera nearest to a view, degrees.
    pub heading_spread_deg: f64,
    /// Horizontal x range of camera centres.
    pub x: (f64, f64),
    /// Horizontal y range of camera centres.
    pub y: (f64, f64),
    /// Horizontal `(x, y)` ranges of the points views are aimed at (the training flight's
    /// footprint, grown by a quarter of the mesh's extent; the explicit footprint when one is set).
    pub aim: ((f64, f64), (f64, f64)),
    /// Highest camera centre (z), when the mesh is taller than the flight.
    pub z_cap: Option<f64>,
    /// The scene's largest extent, metres (the unit every default is relative to).
    pub extent: f64,
    /// Least share of a view that must see the front of the mesh.
    pub min_coverage: f64,
    /// The mesh's lowest level: the ground beyond its outline.
    ground: f64,
    /// Training cameras as `(x, y, heading in radians)`, at most [`MAX_HEADED_CAMERAS`] of them
    /// (evenly thinned): a view takes the heading of the one nearest to where it looks.
    headed: Vec<(f64, f64, f64)>,
}

impl fmt::Display for Envelope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = &self.training;
        write!(
            f,
            "training flight: altitude {:.3}–{:.3} m, tilt {:.0}–{:.0}°, heading {:.0}° ± {:.0}°; \
             rendered views: altitude {:.3}–{:.3} m, tilt {:.0}–{:.0}°, heading ± {:.0}° of the \
             nearest training camera's, x {:.3}–{:.3}, y {:.3}–{:.3}, seeing ≥ {:.0} % of the mesh (scene \
             extent {:.3} m)",
            t.altitude.0,
            t.altitude.1,
            t.tilt_deg.0,
            t.tilt_deg.1,
            t.heading_centre_deg,
            t.heading_half_spread_deg,
            self.altitude.0,
            self.altitude.1,
            self.tilt_deg.0,
            self.tilt_deg.1,
            self.heading_spread_deg,
            self.x.0,
            self.x.1,
            self.y.0,
            self.y.1,
            100.0 * self.min_coverage,
            self.extent
        )
    }
}

/// Tilt of a camera's optical axis from nadir in a z-up world, degrees (0 straight down, 90
/// horizontal, above 90 looking up).
pub fn tilt_deg(pose: &Pose) -> f64 {
    (-pose.viewing_direction().z)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Heading of a camera, radians (0 = +x, counter-clockwise): the azimuth of optical axis plus
/// image-up (camera `z − y`), which points "forward" for nadir, oblique and horizontal views alike.
/// `None` when that direction is vertical (a camera rolled by 90° and more).
pub fn heading(pose: &Pose) -> Option<f64> {
    let f = pose.orientation * Vector3::new(0.0, -1.0, 1.0);
    (f.x.hypot(f.y) > 1e-9).then(|| f.y.atan2(f.x))
}

/// A camera at `eye` with heading `heading` (radians) and tilt from nadir `tilt` (radians), no roll:
/// image-up lies in the vertical plane of the optical axis.
pub fn pose_from_heading_tilt(eye: Vector3<f64>, heading: f64, tilt: f64) -> Pose {
    let (sh, ch) = heading.sin_cos();
    let (st, ct) = tilt.sin_cos();
    let z = Vector3::new(ch * st, sh * st, -ct);
    let up = Vector3::new(ch * ct, sh * ct, st);
    let y = -up;
    let x = y.cross(&z);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Pose::new(eye, UnitQuaternion::from_rotation_matrix(&r))
}

/// The smallest arc holding every angle (radians): `(centre, half width)`, both radians.
fn heading_arc(headings: &[f64]) -> (f64, f64) {
    if headings.is_empty() {
        return (0.0, std::f64::consts::PI);
    }
    let tau = std::f64::consts::TAU;
    let mut a: Vec<f64> = headings.iter().map(|h| h.rem_euclid(tau)).collect();
    a.sort_by(f64::total_cmp);
    // The largest gap between neighbours (cyclically) is what the arc leaves out.
    let (mut gap, mut after) = (a[0] + tau - a[a.len() - 1], a[0]);
    for w in a.windows(2) {
        if w[1] - w[0] > gap {
            gap = w[1] - w[0];
            after = w[1];
        }
    }
    let width = tau - gap;
    ((after + width / 2.0).rem_euclid(tau), width / 2.0)
}

/// The height of the highest surface point straight below `p` (or `None` when there is none): a
/// vertical ray cast against the mesh through a uniform grid over the triangles' footprints.
pub struct SurfaceProbe<'a> {
    scene: &'a Scene,
    lo: (f64, f64),
    cell: (f64, f64),
    n: usize,
    cells: Vec<Vec<u32>>,
}

impl<'a> SurfaceProbe<'a> {
    /// Indexes `scene`'s triangles (vertical ones, which no vertical ray hits, are left out).
    pub fn new(scene: &'a Scene) -> Self {
        let (lo, hi) = scene.bounds();
        let n = ((scene.triangle_count() as f64).sqrt().ceil() as usize).clamp(1, 256);
        let cell = (
            ((hi.x - lo.x) / n as f64).max(1e-12),
            ((hi.y - lo.y) / n as f64).max(1e-12),
        );
        let mut cells = vec![Vec::new(); n * n];
        for (t, tri) in scene.triangles.iter().enumerate() {
            let [a, b, c] = tri.vertices.map(|v| scene.positions[v as usize]);
            let area2 = (b - a).xy().perp(&(c - a).xy());
            if area2.abs() < 1e-18 {
                continue;
            }
            let idx = |v: f64, l: f64, s: f64| (((v - l) / s).floor().max(0.0) as usize).min(n - 1);
            let (x0, x1) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
            let (y0, y1) = (a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y));
            for j in idx(y0, lo.y, cell.1)..=idx(y1, lo.y, cell.1) {
                for i in idx(x0, lo.x, cell.0)..=idx(x1, lo.x, cell.0) {
                    cells[j * n + i].push(t as u32);
                }
            }
        }
        Self {
            scene,
            lo: (lo.x, lo.y),
            cell,
            n,
            cells,
        }
    }

    /// The highest surface height under `p` that is at most `p.z` (`None`: nothing below).
    pub fn below(&self, p: &Vector3<f64>) -> Option<f64> {
        let i = ((p.x - self.lo.0) / self.cell.0).floor();
        let j = ((p.y - self.lo.1) / self.cell.1).floor();
        if !(i >= 0.0 && j >= 0.0 && (i as usize) < self.n && (j as usize) < self.n) {
            return None;
        }
        let mut best: Option<f64> = None;
        for &t in &self.cells[j as usize * self.n + i as usize] {
            let tri = &self.scene.triangles[t as usize];
            let [a, b, c] = tri.vertices.map(|v| self.scene.positions[v as usize]);
            let (e1, e2, q) = ((b - a).xy(), (c - a).xy(), (p - a).xy());
            let d = e1.perp(&e2);
            let u = q.perp(&e2) / d;
            let v = e1.perp(&q) / d;
            if u < -1e-12 || v < -1e-12 || u + v > 1.0 + 1e-12 {
                continue;
            }
            let z = a.z + u * (b.z - a.z) + v * (c.z - a.z);
            if z <= p.z + 1e-12 && best.is_none_or(|b| z > b) {
                best = Some(z);
            }
        }
        best
    }
}

impl Envelope {
    /// Measures the training flight and widens it (see the module docs). Fails when no training
    /// pose is finite, the mesh is empty, or an explicit range is out of order.
    pub fn derive(
        scene: &Scene,
        training: &[Pose],
        config: &EnvelopeConfig,
    ) -> Result<Self, RenderError> {
        Self::derive_with(scene, training, config, None)
    }

    /// [`Envelope::derive`]; with `camera`, the default coverage threshold also considers what
    /// the training views see through it.
    pub fn derive_with(
        scene: &Scene,
        training: &[Pose],
        config: &EnvelopeConfig,
        camera: Option<&Camera>,
    ) -> Result<Self, RenderError> {
        let bad = |m: String| Err(RenderError::Sampler(m));
        if scene.triangle_count() == 0 {
            return bad("the envelope sampler needs a mesh with triangles".into());
        }
        let finite: Vec<&Pose> = training.iter().filter(|p| p.is_finite()).collect();
        if finite.is_empty() {
            return bad("the envelope sampler needs at least one training pose".into());
        }
        let (lo, hi) = scene.bounds();
        let extent = (hi.x - lo.x).max(hi.y - lo.y).max(hi.z - lo.z);
        if !(extent.is_finite() && extent > 0.0) {
            return bad("the mesh has no extent".into());
        }
        let probe = SurfaceProbe::new(scene);
        let altitudes: Vec<f64> = finite
            .iter()
            .map(|p| p.position.z - probe.below(&p.position).unwrap_or(lo.z))
            .collect();
        let tilts: Vec<f64> = finite.iter().map(|p| tilt_deg(p)).collect();
        let headed: Vec<(f64, f64, f64)> = finite
            .iter()
            .filter_map(|p| heading(p).map(|h| (p.position.x, p.position.y, h)))
            .collect();
        let headings: Vec<f64> = headed.iter().map(|h| h.2).collect();
        let range = |v: &[f64]| {
            v.iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                })
        };
        let (arc_centre, arc_half) = heading_arc(&headings);
        let train_alt = range(&altitudes);
        let train_tilt = range(&tilts);
        let training_ranges = FlightRanges {
            altitude: train_alt,
            tilt_deg: train_tilt,
            heading_half_spread_deg: arc_half.to_degrees(),
            heading_centre_deg: arc_centre.to_degrees(),
        };
        // A mesh taller than the flight encloses it (a hall): stay under 90 % of its height.
        let height = hi.z - lo.z;
        let tall = height > 1.5 * train_alt.1.max(0.0);
        let altitude = config.altitude.unwrap_or_else(|| {
            let low = 0.4 * train_alt.0.max(0.0);
            let high = if tall {
                (0.9 * height).max(train_alt.1)
            } else {
                train_alt.1 + 0.5 * (hi.x - lo.x).max(hi.y - lo.y)
            };
            (low.max(1e-3 * extent), high)
        });
        let tilt = config.tilt_deg.unwrap_or_else(|| {
            let m = config.tilt_margin_deg.max(0.0);
            (
                (train_tilt.0 - m).max(0.0),
                (train_tilt.1 + m).min(train_tilt.1.max(90.0)),
            )
        });
        let xs: Vec<f64> = finite.iter().map(|p| p.position.x).collect();
        let ys: Vec<f64> = finite.iter().map(|p| p.position.y).collect();
        let widen = |(a, b): (f64, f64), grow: f64| (a - grow, b + grow);
        let margin = 0.25 * (hi.x - lo.x).max(hi.y - lo.y);
        // Where views are aimed: what the training flight overflies, grown by a quarter of the
        // mesh's extent.
        let aim = (widen(range(&xs), margin), widen(range(&ys), margin));
        let footprint = config.footprint.unwrap_or_else(|| {
            let reach = altitude.1 * tilt.1.min(AIM_TILT_DEG).to_radians().tan();
            let grow = margin.max(reach);
            (widen(range(&xs), grow), widen(range(&ys), grow))
        });
        let aim = config.footprint.unwrap_or(aim);
        let min_coverage = match (config.min_coverage, camera) {
            (Some(c), _) => c,
            (None, None) => DEFAULT_COVERAGE,
            (None, Some(camera)) => {
                let renderer = coverage_renderer(scene, camera, config, extent)?;
                let mut seen: Vec<f64> = finite
                    .iter()
                    .map(|p| renderer.coverage(p).front_fraction())
                    .collect();
                seen.sort_by(f64::total_cmp);
                let tenth = seen[(seen.len() - 1) / 10];
                DEFAULT_COVERAGE.min(0.8 * tenth).max(0.05)
            }
        };
        let ordered = |r: (f64, f64)| r.0.is_finite() && r.1.is_finite() && r.0 <= r.1;
        if !(ordered(altitude) && altitude.0 > 0.0) {
            return bad(format!(
                "altitude range {altitude:?} must be positive and ordered"
            ));
        }
        if !(ordered(tilt) && tilt.0 >= 0.0 && tilt.1 <= 180.0) {
            return bad(format!("tilt range {tilt:?} must be ordered within 0–180°"));
        }
        if !(ordered(footprint.0) && ordered(footprint.1)) {
            return bad(format!("footprint {footprint:?} must be ordered"));
        }
        if !(config.heading_spread_deg.is_finite() && config.heading_spread_deg >= 0.0) {
            return bad("the heading spread must be a non-negative angle".into());
        }
        if !(min_coverage.is_finite() && (0.0..=1.0).contains(&min_coverage)) {
            return bad(format!("coverage {min_coverage} must be within 0–1"));
        }
        Ok(Self {
            training: training_ranges,
            altitude,
            tilt_deg: tilt,
            heading_spread_deg: config.heading_spread_deg.min(180.0),
            x: footprint.0,
            y: footprint.1,
            aim,
            z_cap: tall.then_some(lo.z + 0.95 * height),
            extent,
            min_coverage,
            ground: lo.z,
            headed: if headed.is_empty() {
                vec![(0.0, 0.0, 0.0)]
            } else {
                let step = headed.len().div_ceil(MAX_HEADED_CAMERAS);
                headed.into_iter().step_by(step).collect()
            },
        })
    }

    /// Heading of the training camera nearest to `(x, y)` horizontally, radians.
    fn heading_near(&self, (x, y): (f64, f64)) -> f64 {
        let d = |&(a, b, _): &(f64, f64, f64)| (a - x).powi(2) + (b - y).powi(2);
        self.headed
            .iter()
            .min_by(|p, q| d(p).total_cmp(&d(q)))
            .map_or(0.0, |p| p.2)
    }

    /// Draws one candidate pose (not yet checked for coverage); `None` when the drawn position has
    /// no surface below it or breaks the height cap.
    ///
    /// With `aim`, a view tilted less than [`AIM_TILT_DEG`] is aimed: a point is drawn in
    /// [`Envelope::aim`], the view takes the heading of the training camera nearest to that point
    /// (plus up to ± the heading spread), and the camera is placed behind the point along that
    /// heading, `altitude · tan(tilt)` away, so that its optical axis meets the ground near it and
    /// it looks the way the survey looked there (a view at a random place and heading mostly
    /// looks past the scene). A near-horizontal view, or an aimed one that would stand outside
    /// the footprint, stands at a random place of the footprint with the heading of the training
    /// camera nearest to it.
    fn candidate(&self, probe: &SurfaceProbe<'_>, aim: bool, rng: &mut impl Rng) -> Option<Pose> {
        let spread = self.heading_spread_deg.to_radians();
        let offset = if spread > 0.0 {
            rng.random_range(-spread..=spread)
        } else {
            0.0
        };
        let tilt_deg = uniform(rng, self.tilt_deg);
        let altitude = uniform(rng, self.altitude);
        let inside = |(x, y): (f64, f64)| {
            (self.x.0..=self.x.1).contains(&x) && (self.y.0..=self.y.1).contains(&y)
        };
        let aimed = (aim && tilt_deg < AIM_TILT_DEG)
            .then(|| {
                let back = altitude * tilt_deg.to_radians().tan();
                let target = (uniform(rng, self.aim.0), uniform(rng, self.aim.1));
                let heading = self.heading_near(target) + offset;
                let eye = (
                    target.0 - back * heading.cos(),
                    target.1 - back * heading.sin(),
                );
                (eye, heading)
            })
            .filter(|&(eye, _)| inside(eye));
        let ((x, y), heading) = aimed.unwrap_or_else(|| {
            let eye = (uniform(rng, self.x), uniform(rng, self.y));
            (eye, self.heading_near(eye) + offset)
        });
        let above = Vector3::new(x, y, f64::INFINITY);
        let top = probe.below(&above);
        let ground = top.unwrap_or(self.ground);
        let z = ground + altitude;
        if self.z_cap.is_some_and(|cap| z > cap) {
            return None;
        }
        let eye = Vector3::new(x, y, z);
        // The surface right under the camera must be what it stands over (not a roof above it).
        if probe.below(&eye) != top {
            return None;
        }
        Some(pose_from_heading_tilt(eye, heading, tilt_deg.to_radians()))
    }
}

/// `count` views in the envelope of `config` (derived against `scene` and the training poses),
/// each seeing at least `min_coverage` of the front of the mesh. View `i` uses its own random
/// stream, so results do not depend on the thread count.
pub fn envelope(
    scene: &Scene,
    camera: &Camera,
    training: &[Pose],
    count: usize,
    config: &EnvelopeConfig,
    seed: u64,
) -> Result<Vec<Pose>, RenderError> {
    let env = Envelope::derive_with(scene, training, config, Some(camera))?;
    sample_in(scene, camera, &env, count, config, seed)
}

/// [`EnvelopeConfig::min_coverage`]'s default ceiling.
const DEFAULT_COVERAGE: f64 = 0.5;

/// At most this many training cameras are searched for the one nearest a view (a larger flight is
/// evenly thinned to it): bounds the work per candidate whatever the training set's size.
pub const MAX_HEADED_CAMERAS: usize = 4096;

/// Views tilted less than this from nadir (degrees) are aimed at a point of the training
/// footprint; the default footprint reaches as far as such a view stands back from it.
pub const AIM_TILT_DEG: f64 = 75.0;

/// The low-resolution renderer coverage is measured with.
fn coverage_renderer<'a>(
    scene: &'a Scene,
    camera: &Camera,
    config: &EnvelopeConfig,
    extent: f64,
) -> Result<Renderer<'a>, RenderError> {
    let w = config.coverage_width.clamp(8, camera.width.max(8));
    let h = ((camera.height as f64 * w as f64 / camera.width as f64).round() as u32).max(1);
    let small = camera.resized(w.min(camera.width), h.min(camera.height));
    Renderer::new(
        scene,
        &small,
        &RenderOptions {
            near: 1e-4 * extent,
            ..RenderOptions::default()
        },
    )
}

/// [`envelope`] with an already derived [`Envelope`].
pub fn sample_in(
    scene: &Scene,
    camera: &Camera,
    env: &Envelope,
    count: usize,
    config: &EnvelopeConfig,
    seed: u64,
) -> Result<Vec<Pose>, RenderError> {
    let renderer = coverage_renderer(scene, camera, config, env.extent)?;
    let probe = SurfaceProbe::new(scene);
    (0..count)
        .into_par_iter()
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64 + 1);
            for attempt in 0..config.max_attempts.max(1) {
                // Aimed and freely placed candidates alternate: aiming at the ground under the
                // training flight finds views of terrain, floors and tables quickly, free placement
                // the views of what stands upright (a facade seen from the side).
                let aim = attempt % 2 == 0;
                let Some(pose) = env.candidate(&probe, aim, &mut rng) else {
                    continue;
                };
                if renderer.coverage(&pose).front_fraction() >= env.min_coverage {
                    return Ok(pose);
                }
            }
            Err(RenderError::Sampler(format!(
                "envelope: no view {i} seeing ≥ {:.0} % of the mesh after {} attempts in {env}; \
                 widen the ranges or lower the coverage",
                env.min_coverage * 100.0,
                config.max_attempts
            )))
        })
        .collect()
}

fn uniform(rng: &mut impl Rng, (a, b): (f64, f64)) -> f64 {
    if b > a { rng.random_range(a..=b) } else { a }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_and_tilt_round_trip_through_a_pose() {
        for &(h, t) in &[
            (0.0, 0.0),
            (1.0, 0.3),
            (-2.0, 1.2),
            (3.0, std::f64::consts::FRAC_PI_2),
        ] {
            let p = pose_from_heading_tilt(Vector3::zeros(), h, t);
            assert!((tilt_deg(&p) - t.to_degrees()).abs() < 1e-9);
            let dh = (heading(&p).unwrap() - h).rem_euclid(std::f64::consts::TAU);
            assert!(
                !(1e-9..=std::f64::consts::TAU - 1e-9).contains(&dh),
                "{h} {t} {dh}"
            );
            // No roll: camera x stays horizontal.
            assert!((p.orientation * Vector3::x()).z.abs() < 1e-12);
            // A proper rotation.
            assert!((p.rotation_matrix().determinant() - 1.0).abs() < 1e-12);
        }
        // A nadir camera with image-up towards +y, built independently with look_at.
        let p = Pose::look_at(Vector3::zeros(), -Vector3::z(), Vector3::z()).unwrap();
        assert!((heading(&p).unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn the_heading_arc_is_the_smallest_one() {
        let d = |v: f64| v.to_radians();
        let (c, w) = heading_arc(&[d(350.0), d(10.0), d(0.0)]);
        assert!((w - d(10.0)).abs() < 1e-9);
        assert!(c.min(std::f64::consts::TAU - c) < 1e-9);
        let (_, w) = heading_arc(&[d(0.0), d(120.0), d(240.0)]);
        assert!((w - d(120.0)).abs() < 1e-9);
        let (c, w) = heading_arc(&[d(90.0)]);
        assert!(w.abs() < 1e-12 && (c - d(90.0)).abs() < 1e-9);
    }
}
