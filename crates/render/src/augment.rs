//! Photometric augmentation: exposure, white balance, gamma, blur, noise and JPEG re-encoding of an
//! RGB image, with parameters drawn from a seeded RNG. Never a geometric change: the pose label of
//! the image stays valid (blur is centred, so no pixel moves).
//!
//! ```
//! use rand::SeedableRng;
//! use squeezepose_render::{PhotometricConfig, RgbImage, augment};
//!
//! let image = RgbImage::from_pixel(64, 48, image::Rgb([120, 100, 80]));
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
//! let out = augment(&image, &PhotometricConfig::default(), &mut rng);
//! assert_eq!(out.dimensions(), image.dimensions());
//! ```

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Ranges the augmentation parameters are drawn from (each uniformly).
#[derive(Clone, Debug, PartialEq)]
pub struct PhotometricConfig {
    /// Exposure change in stops: gain `2^U(−s, s)`.
    pub exposure_stops: f32,
    /// White balance: per-channel gain `exp(U(−w, w))`.
    pub white_balance: f32,
    /// Gamma: exponent `exp(U(−ln g, ln g))`, so within `[1/g, g]` (g ≥ 1).
    pub gamma_max: f32,
    /// Probability of a Gaussian blur.
    pub blur_probability: f32,
    /// Largest blur σ in pixels (drawn in `U(0, max)`).
    pub blur_sigma_max: f32,
    /// Largest noise σ in 8-bit levels (drawn in `U(0, max)`), independent per pixel and channel.
    pub noise_sigma_max: f32,
    /// Probability of re-encoding as JPEG.
    pub jpeg_probability: f32,
    /// JPEG quality range (inclusive).
    pub jpeg_quality: (u8, u8),
}

impl Default for PhotometricConfig {
    fn default() -> Self {
        Self {
            exposure_stops: 0.5,
            white_balance: 0.1,
            gamma_max: 1.25,
            blur_probability: 0.3,
            blur_sigma_max: 1.5,
            noise_sigma_max: 4.0,
            jpeg_probability: 0.5,
            jpeg_quality: (40, 95),
        }
    }
}

impl PhotometricConfig {
    /// The identity: every range empty, every probability zero.
    pub fn none() -> Self {
        Self {
            exposure_stops: 0.0,
            white_balance: 0.0,
            gamma_max: 1.0,
            blur_probability: 0.0,
            blur_sigma_max: 0.0,
            noise_sigma_max: 0.0,
            jpeg_probability: 0.0,
            jpeg_quality: (95, 95),
        }
    }
}

/// One draw of augmentation parameters, applied by [`PhotometricParams::apply`].
#[derive(Clone, Debug, PartialEq)]
pub struct PhotometricParams {
    /// Exposure gain (1 = unchanged).
    pub exposure_gain: f32,
    /// Per-channel white-balance gains.
    pub channel_gains: [f32; 3],
    /// Gamma exponent applied to 0..1 values (1 = unchanged).
    pub gamma: f32,
    /// Gaussian blur σ in pixels (0 = none).
    pub blur_sigma: f32,
    /// Noise σ in 8-bit levels (0 = none).
    pub noise_sigma: f32,
    /// Seed of the noise pattern.
    pub noise_seed: u64,
    /// JPEG re-encoding quality, if any.
    pub jpeg_quality: Option<u8>,
}

impl PhotometricParams {
    /// Parameters that change nothing.
    pub fn identity() -> Self {
        Self {
            exposure_gain: 1.0,
            channel_gains: [1.0; 3],
            gamma: 1.0,
            blur_sigma: 0.0,
            noise_sigma: 0.0,
            noise_seed: 0,
            jpeg_quality: None,
        }
    }

    /// Draws parameters from the ranges of `config`.
    pub fn sample(config: &PhotometricConfig, rng: &mut impl Rng) -> Self {
        let sym = |rng: &mut dyn rand::RngCore, a: f32| -> f32 {
            if a > 0.0 {
                rng.random_range(-a..=a)
            } else {
                0.0
            }
        };
        let exposure_gain = sym(rng, config.exposure_stops).exp2();
        let channel_gains = [0; 3].map(|_| sym(rng, config.white_balance).exp());
        let gamma = sym(rng, config.gamma_max.max(1.0).ln()).exp();
        let blur = rng.random::<f32>() < config.blur_probability;
        let blur_sigma = if blur {
            sym(rng, config.blur_sigma_max).abs()
        } else {
            0.0
        };
        let noise_sigma = sym(rng, config.noise_sigma_max).abs();
        let noise_seed = rng.random();
        let jpeg = rng.random::<f32>() < config.jpeg_probability;
        let (lo, hi) = config.jpeg_quality;
        let jpeg_quality = jpeg.then(|| rng.random_range(lo.min(hi)..=hi.max(lo)).clamp(1, 100));
        Self {
            exposure_gain,
            channel_gains,
            gamma,
            blur_sigma,
            noise_sigma,
            noise_seed,
            jpeg_quality,
        }
    }

    /// Draws the parameters of view `index` of a run seeded with `seed`: each view has its own
    /// random stream, so the result depends on neither the order nor the thread that asks.
    pub fn for_view(config: &PhotometricConfig, seed: u64, index: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index.wrapping_add(1));
        Self::sample(config, &mut rng)
    }

    /// Applies the parameters: exposure and white balance (gains on the 0..1 values, clipped), gamma,
    /// blur, noise, quantization to 8 bits, then JPEG re-encoding. Same size, same geometry.
    pub fn apply(&self, image: &RgbImage) -> RgbImage {
        let (w, h) = image.dimensions();
        let (w, h) = (w as usize, h as usize);
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            let gain = self.exposure_gain * self.channel_gains[c];
            for (v, out) in table.iter_mut().enumerate() {
                let x = (v as f32 / 255.0 * gain).clamp(0.0, 1.0);
                *out = x.powf(self.gamma) * 255.0;
            }
        }
        let mut values: Vec<f32> = image
            .as_raw()
            .chunks_exact(3)
            .flat_map(|p| {
                [
                    lut[0][p[0] as usize],
                    lut[1][p[1] as usize],
                    lut[2][p[2] as usize],
                ]
            })
            .collect();
        if self.blur_sigma > 0.05 && w > 0 && h > 0 {
            values = gaussian_blur(&values, w, h, self.blur_sigma);
        }
        if self.noise_sigma > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(self.noise_seed);
            let mut spare: Option<f32> = None;
            for v in &mut values {
                let g = match spare.take() {
                    Some(g) => g,
                    None => {
                        // Box–Muller: two independent standard normals.
                        let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
                        let u2: f32 = rng.random();
                        let r = (-2.0 * u1.ln()).sqrt();
                        let t = std::f32::consts::TAU * u2;
                        spare = Some(r * t.sin());
                        r * t.cos()
                    }
                };
                *v += g * self.noise_sigma;
            }
        }
        let raw: Vec<u8> = values
            .iter()
            .map(|v| v.round().clamp(0.0, 255.0) as u8)
            .collect();
        let out = RgbImage::from_raw(w as u32, h as u32, raw).expect("same size");
        match self.jpeg_quality {
            Some(q) => jpeg_round_trip(&out, q).unwrap_or(out),
            None => out,
        }
    }
}

/// Draws parameters from `config` with `rng` and applies them to `image`.
pub fn augment(image: &RgbImage, config: &PhotometricConfig, rng: &mut impl Rng) -> RgbImage {
    PhotometricParams::sample(config, rng).apply(image)
}

/// Separable Gaussian blur of interleaved RGB values, edges clamped.
fn gaussian_blur(values: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / sum).collect();
    let mut tmp = vec![0f32; values.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for (k, &kv) in kernel.iter().enumerate() {
                let xx = (x as isize + k as isize - radius).clamp(0, w as isize - 1) as usize;
                let i = (y * w + xx) * 3;
                for c in 0..3 {
                    acc[c] += kv * values[i + c];
                }
            }
            tmp[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&acc);
        }
    }
    let mut out = vec![0f32; values.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for (k, &kv) in kernel.iter().enumerate() {
                let yy = (y as isize + k as isize - radius).clamp(0, h as isize - 1) as usize;
                let i = (yy * w + x) * 3;
                for c in 0..3 {
                    acc[c] += kv * tmp[i + c];
                }
            }
            out[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&acc);
        }
    }
    out
}

fn jpeg_round_trip(image: &RgbImage, quality: u8) -> Option<RgbImage> {
    let mut bytes = Vec::new();
    let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality);
    image.write_with_encoder(encoder).ok()?;
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg).ok()?;
    Some(decoded.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A test card: gradients and a bright square away from the centre.
    fn card() -> RgbImage {
        RgbImage::from_fn(64, 48, |x, y| {
            if (40..52).contains(&x) && (8..20).contains(&y) {
                image::Rgb([250, 250, 250])
            } else {
                image::Rgb([(x * 3) as u8, (y * 4) as u8, 90])
            }
        })
    }

    fn mean(img: &RgbImage) -> [f64; 3] {
        let mut s = [0f64; 3];
        for p in img.pixels() {
            for c in 0..3 {
                s[c] += p[c] as f64;
            }
        }
        s.map(|v| v / (img.width() * img.height()) as f64)
    }

    #[test]
    fn identity_changes_nothing_and_seeds_reproduce() {
        let img = card();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(augment(&img, &PhotometricConfig::none(), &mut rng), img);
        assert_eq!(PhotometricParams::identity().apply(&img), img);
        let a = augment(
            &img,
            &PhotometricConfig::default(),
            &mut ChaCha8Rng::seed_from_u64(5),
        );
        let b = augment(
            &img,
            &PhotometricConfig::default(),
            &mut ChaCha8Rng::seed_from_u64(5),
        );
        assert_eq!(a, b);
        let c = augment(
            &img,
            &PhotometricConfig::default(),
            &mut ChaCha8Rng::seed_from_u64(6),
        );
        assert_ne!(a, c);
    }

    #[test]
    fn exposure_white_balance_and_gamma_follow_their_formulas() {
        let img = RgbImage::from_pixel(8, 8, image::Rgb([100, 100, 100]));
        let p = PhotometricParams {
            exposure_gain: 2.0,
            channel_gains: [1.0, 0.5, 1.0],
            gamma: 2.0,
            ..PhotometricParams::identity()
        };
        let out = p.apply(&img);
        // (100/255 · 2)² · 255 = 156.86; green (100/255)² · 255 = 39.2.
        assert_eq!(out.get_pixel(3, 3).0, [157, 39, 157]);
    }

    #[test]
    fn blur_noise_and_jpeg_keep_size_and_geometry() {
        let img = card();
        let p = PhotometricParams {
            blur_sigma: 1.2,
            noise_sigma: 3.0,
            noise_seed: 9,
            jpeg_quality: Some(60),
            ..PhotometricParams::identity()
        };
        let out = p.apply(&img);
        assert_eq!(out.dimensions(), img.dimensions());
        // The bright square stays where it was: its centroid moves by less than half a pixel.
        let centroid = |im: &RgbImage| {
            let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
            for (x, y, px) in im.enumerate_pixels() {
                let b = (px[2] as f64 - 150.0).max(0.0);
                sx += b * x as f64;
                sy += b * y as f64;
                n += b;
            }
            (sx / n, sy / n)
        };
        let (a, b) = (centroid(&img), centroid(&out));
        assert!(
            (a.0 - b.0).abs() < 0.5 && (a.1 - b.1).abs() < 0.5,
            "{a:?} vs {b:?}"
        );
        // Noise and blur preserve the mean closely.
        let (ma, mb) = (mean(&img), mean(&out));
        for c in 0..3 {
            assert!((ma[c] - mb[c]).abs() < 2.0, "{ma:?} vs {mb:?}");
        }
        // Noise alone has about the requested σ.
        let flat = RgbImage::from_pixel(100, 100, image::Rgb([128, 128, 128]));
        let noisy = PhotometricParams {
            noise_sigma: 5.0,
            noise_seed: 3,
            ..PhotometricParams::identity()
        }
        .apply(&flat);
        let var: f64 = noisy
            .as_raw()
            .iter()
            .map(|&v| (v as f64 - 128.0).powi(2))
            .sum::<f64>()
            / noisy.as_raw().len() as f64;
        assert!((var.sqrt() - 5.0).abs() < 0.3, "σ = {}", var.sqrt());
    }
}
