//! The one preprocessing function of squeezepose, used by training, evaluation and serving alike:
//! same bytes in → same tensor out, everywhere.
//!
//! 1. Sniff the format (JPEG or PNG) and read the size from the header; refuse images over
//!    [`MAX_PIXELS`] before any pixel is decoded.
//! 2. Decode. A JPEG at least twice the needed size is decoded at 1/2, 1/4 or 1/8 scale in the DCT
//!    domain (the largest reduction that still leaves at least the needed pixels). A baseline JPEG
//!    goes through [`crate::jpeg_dc`] (at 1/8 luma from the DC terms; otherwise each output pixel
//!    the mean of the inverse DCT over its cell, computed from the coefficients; several times
//!    faster than `jpeg-decoder`); other variants, and data that decoder finds corrupt, go through
//!    `jpeg-decoder` at the same scale.
//! 3. Resize and crop by the model's [`ResizePolicy`] with `fast_image_resize` (SIMD, bilinear
//!    convolution filter). An image already at the target size is not resampled.
//! 4. Normalize to `(rgb / 255 − mean) / std` with the ImageNet mean/std, planar `[3, H, W]`.

use std::io::Cursor;

use fast_image_resize as fir;

use crate::spec::{IMAGENET_MEAN, IMAGENET_STD, ModelSpec};
use crate::weights::{ModelMeta, ResizePolicy};

/// Largest image accepted, in pixels (100 megapixels), checked from the header before decoding.
pub const MAX_PIXELS: u64 = 100_000_000;

/// Why an image could not be preprocessed.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// No bytes at all.
    #[error("the image is empty (0 bytes)")]
    Empty,
    /// Neither a JPEG nor a PNG signature.
    #[error("not a JPEG or PNG image")]
    UnsupportedFormat,
    /// The header announces more pixels than [`MAX_PIXELS`] (a decompression bomb or simply too big).
    #[error("image is {width}x{height} = {} megapixels, more than the {} accepted", megapixels(*.width, *.height), MAX_PIXELS / 1_000_000)]
    TooLarge {
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
    },
    /// The header announces a zero-sized image.
    #[error("image has zero width or height")]
    ZeroSize,
    /// The decoder rejected the data (corrupt or truncated file, unsupported variant).
    #[error("cannot decode {format} image: {message}")]
    Decode {
        /// `JPEG` or `PNG`.
        format: &'static str,
        /// The decoder's message.
        message: String,
    },
    /// A raw RGB buffer whose length does not match its size.
    #[error("RGB buffer of {len} bytes does not hold {width}x{height} pixels")]
    BadBuffer {
        /// Buffer length.
        len: usize,
        /// Claimed width.
        width: u32,
        /// Claimed height.
        height: u32,
    },
    /// Resampling failed (should not happen for valid sizes).
    #[error("resize failed: {0}")]
    Resize(String),
}

fn megapixels(width: u32, height: u32) -> u64 {
    width as u64 * height as u64 / 1_000_000
}

/// Image container formats the preprocessing reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    /// JPEG (baseline or progressive; grayscale, YCbCr, CMYK).
    Jpeg,
    /// PNG (any bit depth and colour type; alpha is dropped).
    Png,
}

/// What [`Preprocessor::run_into`] did, for logs and benchmarks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PreprocessInfo {
    /// Container format.
    pub format: ImageFormat,
    /// Size from the header.
    pub original: (u32, u32),
    /// Size after decoding (smaller than `original` when the JPEG was decoded at reduced scale).
    pub decoded: (u32, u32),
    /// Whether a resample was needed (false when the decoded image already had the target size).
    pub resampled: bool,
    /// Whether the JPEG was decoded by the fast reduced-scale decoder ([`crate::jpeg_dc`]) rather
    /// than `jpeg-decoder`.
    pub fast_jpeg: bool,
}

/// A reusable preprocessing configuration: target size and resize policy (taken from the model).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Preprocessor {
    /// Target width.
    pub width: u32,
    /// Target height.
    pub height: u32,
    /// Resize policy.
    pub policy: ResizePolicy,
}

/// An 8-bit RGB image in row-major interleaved order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub data: Vec<u8>,
}

impl Preprocessor {
    /// A preprocessor for `width`×`height` input and `policy`.
    pub fn new(width: u32, height: u32, policy: ResizePolicy) -> Self {
        Self {
            width,
            height,
            policy,
        }
    }

    /// The preprocessor a model file prescribes.
    pub fn for_model(spec: &ModelSpec, meta: &ModelMeta) -> Self {
        Self::new(
            spec.input_width as u32,
            spec.input_height as u32,
            meta.resize,
        )
    }

    /// Number of floats in one output tensor (`3 * width * height`).
    pub fn tensor_len(&self) -> usize {
        3 * self.width as usize * self.height as usize
    }

    /// Decodes and preprocesses encoded image bytes into a new `[3, H, W]` tensor.
    pub fn run(&self, bytes: &[u8]) -> Result<Vec<f32>, ImageError> {
        let mut out = vec![0.0; self.tensor_len()];
        self.run_into(bytes, &mut out)?;
        Ok(out)
    }

    /// Decodes and preprocesses into `out` (length [`Preprocessor::tensor_len`], e.g. one slot of a
    /// batch tensor).
    ///
    /// # Panics
    /// When `out` has the wrong length (a caller bug, not a property of the image).
    pub fn run_into(&self, bytes: &[u8], out: &mut [f32]) -> Result<PreprocessInfo, ImageError> {
        assert_eq!(
            out.len(),
            self.tensor_len(),
            "output slot has the wrong length"
        );
        let (format, width, height) = read_header(bytes)?;
        let (image, fast_jpeg) = match format {
            ImageFormat::Jpeg => self.decode_jpeg(bytes, width, height)?,
            ImageFormat::Png => (decode_png(bytes)?, false),
        };
        let resampled = self.rgb_into(&image, out)?;
        Ok(PreprocessInfo {
            format,
            original: (width, height),
            decoded: (image.width, image.height),
            resampled,
            fast_jpeg,
        })
    }

    /// Preprocesses an already decoded RGB image (rendered views, tests) the same way as
    /// [`Preprocessor::run`] does after decoding.
    pub fn run_rgb(&self, image: &RgbImage) -> Result<Vec<f32>, ImageError> {
        let mut out = vec![0.0; self.tensor_len()];
        self.rgb_into(image, &mut out)?;
        Ok(out)
    }

    /// The source rectangle `(left, top, width, height)` the policy maps onto the target.
    pub fn source_rect(&self, width: u32, height: u32) -> (f64, f64, f64, f64) {
        let (w, h) = (width as f64, height as f64);
        match self.policy {
            ResizePolicy::Stretch => (0.0, 0.0, w, h),
            ResizePolicy::CoverCenterCrop => {
                let s = (self.width as f64 / w).max(self.height as f64 / h);
                let (cw, ch) = (
                    (self.width as f64 / s).min(w),
                    (self.height as f64 / s).min(h),
                );
                ((w - cw) / 2.0, (h - ch) / 2.0, cw, ch)
            }
        }
    }

    /// DCT-domain reduction (1, 2, 4 or 8) for a `width`×`height` JPEG: the largest factor that
    /// still leaves at least as many pixels as the policy's source rectangle maps onto the target,
    /// on both axes.
    pub fn jpeg_reduction(&self, width: u32, height: u32) -> u32 {
        let (_, _, cw, ch) = self.source_rect(width, height);
        // Pixels of the source per target pixel on each axis; downscale by at most that.
        let fx = cw / self.width as f64;
        let fy = ch / self.height as f64;
        let limit = fx.min(fy);
        [8u32, 4, 2]
            .into_iter()
            .find(|&d| d as f64 <= limit)
            .unwrap_or(1)
    }

    /// Decodes a JPEG at the reduction [`Preprocessor::jpeg_reduction`] picks; the flag tells
    /// whether the fast reduced-scale decoder did it.
    fn decode_jpeg(
        &self,
        bytes: &[u8],
        width: u32,
        height: u32,
    ) -> Result<(RgbImage, bool), ImageError> {
        let d = self.jpeg_reduction(width, height);
        if d > 1 {
            match crate::jpeg_dc::decode_scaled(bytes, d) {
                Ok(image)
                    if (image.width, image.height) == (width.div_ceil(d), height.div_ceil(d)) =>
                {
                    return Ok((image, true));
                }
                Ok(image) => tracing::debug!(
                    "1/{d}-scale decode gave {}x{} for a {width}x{height} JPEG; using jpeg-decoder",
                    image.width,
                    image.height
                ),
                Err(e) => tracing::debug!("{e}; using jpeg-decoder"),
            }
        }
        decode_jpeg_scaled(bytes, width, height, d).map(|image| (image, false))
    }

    /// Resizes/crops `image` into `out`; returns whether a resample happened.
    fn rgb_into(&self, image: &RgbImage, out: &mut [f32]) -> Result<bool, ImageError> {
        let expected = image.width as usize * image.height as usize * 3;
        if image.data.len() != expected || image.width == 0 || image.height == 0 {
            return Err(ImageError::BadBuffer {
                len: image.data.len(),
                width: image.width,
                height: image.height,
            });
        }
        if image.width == self.width && image.height == self.height {
            normalize_into(&image.data, out);
            return Ok(false);
        }
        let src = fir::images::ImageRef::new(
            image.width,
            image.height,
            &image.data,
            fir::PixelType::U8x3,
        )
        .map_err(|e| ImageError::Resize(e.to_string()))?;
        let mut dst = fir::images::Image::new(self.width, self.height, fir::PixelType::U8x3);
        let (left, top, w, h) = self.source_rect(image.width, image.height);
        let options = fir::ResizeOptions::new()
            .resize_alg(fir::ResizeAlg::Convolution(fir::FilterType::Bilinear))
            .crop(left, top, w, h);
        fir::Resizer::new()
            .resize(&src, &mut dst, &options)
            .map_err(|e| ImageError::Resize(e.to_string()))?;
        normalize_into(dst.buffer(), out);
        Ok(true)
    }
}

/// Decodes a JPEG with `jpeg-decoder` at 1/`d` scale (`d` in 1, 2, 4, 8).
fn decode_jpeg_scaled(
    bytes: &[u8],
    width: u32,
    height: u32,
    d: u32,
) -> Result<RgbImage, ImageError> {
    let err = |e: jpeg_decoder::Error| ImageError::Decode {
        format: "JPEG",
        message: e.to_string(),
    };
    let mut dec = jpeg_decoder::Decoder::new(Cursor::new(bytes));
    dec.set_max_decoding_buffer_size(4 * MAX_PIXELS as usize);
    if d > 1 {
        // Requesting exactly the 1/d size makes the decoder pick that factor.
        let rw = width.div_ceil(d) as u16;
        let rh = height.div_ceil(d) as u16;
        dec.scale(rw, rh).map_err(err)?;
    }
    let pixels = dec.decode().map_err(err)?;
    let info = dec.info().ok_or_else(|| ImageError::Decode {
        format: "JPEG",
        message: "no frame header".into(),
    })?;
    let (w, h) = (info.width as u32, info.height as u32);
    let n = w as usize * h as usize;
    use jpeg_decoder::PixelFormat as P;
    let data = match info.pixel_format {
        P::RGB24 => pixels,
        P::L8 => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
        P::L16 => pixels
            .chunks_exact(2)
            .flat_map(|c| {
                let v = c[0]; // big-endian: the high byte
                [v, v, v]
            })
            .collect(),
        P::CMYK32 => pixels
            .chunks_exact(4)
            .flat_map(|c| {
                let k = c[3] as u16;
                let f = |v: u8| ((v as u16 * k + 127) / 255) as u8;
                [f(c[0]), f(c[1]), f(c[2])]
            })
            .collect(),
    };
    if data.len() != n * 3 {
        return Err(ImageError::Decode {
            format: "JPEG",
            message: format!("decoder returned {} bytes for {w}x{h}", data.len()),
        });
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Preprocesses encoded image bytes for a `width`×`height` model with `policy` (see
/// [`Preprocessor`]).
pub fn preprocess(
    bytes: &[u8],
    width: u32,
    height: u32,
    policy: ResizePolicy,
) -> Result<Vec<f32>, ImageError> {
    Preprocessor::new(width, height, policy).run(bytes)
}

/// Sniffs the format and reads the size from the header only; refuses zero-sized images and images
/// over [`MAX_PIXELS`].
pub fn read_header(bytes: &[u8]) -> Result<(ImageFormat, u32, u32), ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty);
    }
    let format = if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        ImageFormat::Jpeg
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        ImageFormat::Png
    } else {
        return Err(ImageError::UnsupportedFormat);
    };
    let (width, height) = match format {
        ImageFormat::Jpeg => jpeg_size(bytes)?,
        ImageFormat::Png => png_size(bytes)?,
    };
    if width == 0 || height == 0 {
        return Err(ImageError::ZeroSize);
    }
    if width as u64 * height as u64 > MAX_PIXELS {
        return Err(ImageError::TooLarge { width, height });
    }
    Ok((format, width, height))
}

/// Decodes a JPEG or PNG at full resolution to RGB (no resize), with the same header checks.
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, ImageError> {
    let (format, w, h) = read_header(bytes)?;
    match format {
        ImageFormat::Jpeg => decode_jpeg_scaled(bytes, w, h, 1),
        ImageFormat::Png => decode_png(bytes),
    }
}

/// Walks the JPEG markers up to the first start-of-frame and returns its size (no entropy decoding).
fn jpeg_size(bytes: &[u8]) -> Result<(u32, u32), ImageError> {
    let bad = |m: &str| ImageError::Decode {
        format: "JPEG",
        message: m.to_string(),
    };
    let mut i = 2;
    loop {
        // Skip fill bytes before a marker.
        while i < bytes.len() && bytes[i] == 0xFF && bytes.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        if i + 4 > bytes.len() {
            return Err(bad("truncated before the frame header"));
        }
        if bytes[i] != 0xFF {
            return Err(bad("corrupt marker structure before the frame header"));
        }
        let marker = bytes[i + 1];
        let len = u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]) as usize;
        match marker {
            // SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC).
            0xC0..=0xCF if !matches!(marker, 0xC4 | 0xC8 | 0xCC) => {
                if i + 9 > bytes.len() {
                    return Err(bad("truncated frame header"));
                }
                let h = u16::from_be_bytes([bytes[i + 5], bytes[i + 6]]) as u32;
                let w = u16::from_be_bytes([bytes[i + 7], bytes[i + 8]]) as u32;
                return Ok((w, h));
            }
            0xD9 | 0xDA => return Err(bad("no frame header before the image data")),
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                if len < 2 {
                    return Err(bad("corrupt segment length"));
                }
                i += 2 + len;
            }
        }
    }
}

/// Reads the IHDR chunk of a PNG.
fn png_size(bytes: &[u8]) -> Result<(u32, u32), ImageError> {
    if bytes.len() < 24 || &bytes[12..16] != b"IHDR" {
        return Err(ImageError::Decode {
            format: "PNG",
            message: "truncated or missing IHDR header".into(),
        });
    }
    let w = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
    let h = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
    Ok((w, h))
}

fn decode_png(bytes: &[u8]) -> Result<RgbImage, ImageError> {
    let err = |e: png::DecodingError| ImageError::Decode {
        format: "PNG",
        message: e.to_string(),
    };
    let limits = png::Limits {
        bytes: 8 * MAX_PIXELS as usize,
    };
    let mut dec = png::Decoder::new_with_limits(Cursor::new(bytes), limits);
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(err)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ImageError::Decode {
            format: "PNG",
            message: "image too large for this platform".into(),
        })?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(err)?;
    let (w, h) = (frame.width, frame.height);
    let n = w as usize * h as usize;
    let buf = &buf[..frame.buffer_size()];
    use png::ColorType as C;
    let channels = match frame.color_type {
        C::Grayscale => 1,
        C::GrayscaleAlpha => 2,
        C::Rgb => 3,
        C::Rgba => 4,
        C::Indexed => {
            return Err(ImageError::Decode {
                format: "PNG",
                message: "palette not expanded".into(),
            });
        }
    };
    // Rows may be padded only for bit depths below 8, which EXPAND removes.
    if frame.bit_depth != png::BitDepth::Eight || buf.len() != n * channels {
        return Err(ImageError::Decode {
            format: "PNG",
            message: format!(
                "unexpected decoded layout {:?} {:?}",
                frame.color_type, frame.bit_depth
            ),
        });
    }
    let data = match channels {
        3 => buf.to_vec(),
        4 => buf
            .chunks_exact(4)
            .flat_map(|c| [c[0], c[1], c[2]])
            .collect(),
        1 => buf.iter().flat_map(|&v| [v, v, v]).collect(),
        _ => buf
            .chunks_exact(2)
            .flat_map(|c| [c[0], c[0], c[0]])
            .collect(),
    };
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Interleaved RGB u8 → planar normalized f32 through a per-channel lookup table.
fn normalize_into(rgb: &[u8], out: &mut [f32]) {
    let plane = rgb.len() / 3;
    debug_assert_eq!(out.len(), rgb.len());
    let mut lut = [[0f32; 256]; 3];
    for (c, table) in lut.iter_mut().enumerate() {
        for (v, slot) in table.iter_mut().enumerate() {
            *slot = (v as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        r[i] = lut[0][px[0] as usize];
        g[i] = lut[1][px[1] as usize];
        b[i] = lut[2][px[2] as usize];
    }
}
