//! The one preprocessing function of squeezepose, used by training, evaluation and serving alike:
//! same bytes in → same tensor out, everywhere.
//!
//! 1. Sniff the format (JPEG or PNG) and read the size from the header; refuse images over
//!    [`MAX_PIXELS`] before any pixel is decoded, and (for localization and training) images under
//!    [`MIN_SIDE`] pixels on a side. The header reader finds the frame the decoder will decode (it
//!    walks the JPEG markers as `jpeg-decoder` does), the decoder gets a memory limit derived from
//!    that header, and the decoder's own reading of the header must agree with ours before any
//!    pixel is decoded: a file that shows one size to the check and another to the decoder is
//!    refused.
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

/// Largest image accepted, in pixels: 2²⁶ = 67,108,864 (8192×8192; a 64-megapixel phone's
/// 9248×6936 fits), checked from the header before decoding.
///
/// Why this value: one decode must stay near 1 GB of memory along the whole path. Peak memory
/// measured per pixel of the image (jpeg-decoder 0.3, png 0.18, 4096×2048 images):
///
/// | image                        | [`Preprocessor::run`] (224², reduced scale) | [`decode_rgb`] (full) |
/// |------------------------------|---------------------------|------------------------|
/// | baseline JPEG, 4:2:0 / 4:4:4 | 0.4 ([`crate::jpeg_dc`])  | 4.7 / 8.8              |
/// | progressive JPEG, 4:2:0 / 4:4:4 | 4.0 / 7.0              | 8.1 / 14.1             |
/// | progressive CMYK JPEG        | 9.5                       | 18.1                   |
/// | PNG, RGB                     | 3.4                       | 3.1                    |
///
/// (jpeg-decoder keeps a progressive frame's coefficients, 2 bytes per sample, at full size
/// whatever the scale.) At 2²⁶ pixels the preprocessing peaks at 0.64 GB and a full decode at
/// 1.2 GB in the worst case; at the former 100 megapixels they came to 0.95 and 1.8 GB.
pub const MAX_PIXELS: u64 = 1 << 26;

/// Smallest width and height, in pixels, of an image to localize or train on
/// ([`Preprocessor::run`], [`Preprocessor::run_into`]; see [`check_min_size`]): an image under
/// 16×16 carries too little of the scene to estimate a pose from (upscaling it to the model's
/// input invents the rest), so the answer would be noise presented as a pose; a 1×1 image is a
/// probe, not a photo.
pub const MIN_SIDE: u32 = 16;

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
    /// The image is under [`MIN_SIDE`] pixels on a side: too small to localize.
    #[error(
        "image is {width}x{height}, smaller than the {MIN_SIDE}x{MIN_SIDE} pixels needed to localize it"
    )]
    TooSmall {
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
    },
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

impl ImageFormat {
    /// The format of `bytes` from their signature, when it is one the preprocessing reads.
    pub fn sniff(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(Self::Jpeg)
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(Self::Png)
        } else {
            None
        }
    }

    /// Its media type (`image/jpeg`, `image/png`).
    pub fn media_type(self) -> &'static str {
        match self {
            Self::Jpeg => "image/jpeg",
            Self::Png => "image/png",
        }
    }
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
        let header = read_frame(bytes)?;
        let (format, width, height) = (header.format, header.width, header.height);
        check_min_size(width, height)?;
        let (image, fast_jpeg) = match format {
            ImageFormat::Jpeg => self.decode_jpeg(bytes, &header)?,
            ImageFormat::Png => (decode_png(bytes, &header)?, false),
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
    /// whether the fast reduced-scale decoder did it. Both decoders are held to the frame of
    /// `header`.
    fn decode_jpeg(&self, bytes: &[u8], header: &Header) -> Result<(RgbImage, bool), ImageError> {
        let (width, height) = (header.width, header.height);
        let d = self.jpeg_reduction(width, height);
        if d > 1 {
            match crate::jpeg_dc::decode_scaled_frame(bytes, d, Some((width, height))) {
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
        decode_jpeg_scaled(bytes, header, d).map(|image| (image, false))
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

/// Decodes a JPEG with `jpeg-decoder` at 1/`d` scale (`d` in 1, 2, 4, 8), refusing a frame other
/// than the one `header` describes.
///
/// The decoder's own buffer limit is what a frame of the header's size needs (it counts
/// components × width × height of its output, which scaling only makes smaller); but it checks that
/// limit only after decoding every scan, so the real guard is [`jpeg_decoder::Decoder::read_info`],
/// which stops at the frame header: the decoder's width, height and component count must be the
/// header's before any scan is decoded.
fn decode_jpeg_scaled(bytes: &[u8], header: &Header, d: u32) -> Result<RgbImage, ImageError> {
    let err = |e: jpeg_decoder::Error| ImageError::Decode {
        format: "JPEG",
        message: e.to_string(),
    };
    let (width, height) = (header.width, header.height);
    let mut dec = jpeg_decoder::Decoder::new(Cursor::new(bytes));
    dec.set_max_decoding_buffer_size(header.samples());
    dec.read_info().map_err(err)?;
    let info = dec.info().ok_or_else(|| ImageError::Decode {
        format: "JPEG",
        message: "no frame header".into(),
    })?;
    use jpeg_decoder::PixelFormat as P;
    let components = match info.pixel_format {
        P::L8 | P::L16 => 1,
        P::RGB24 => 3,
        P::CMYK32 => 4,
    };
    if (info.width as u32, info.height as u32, components)
        != (width, height, header.components as u32)
    {
        return Err(header.mismatch(info.width as u32, info.height as u32, components));
    }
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
    // The coefficients of a progressive frame go with the decoder, before the RGB copy is made.
    drop(dec);
    let n = w as usize * h as usize;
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
///
/// The size is that of the frame the decoder will decode: JPEG markers are walked as
/// `jpeg-decoder` walks them (see [`jpeg_frame`]), a PNG's IHDR is its first chunk, as the `png`
/// crate requires. It does not apply [`MIN_SIDE`] (storing a small image is not an error; see
/// [`check_min_size`]).
pub fn read_header(bytes: &[u8]) -> Result<(ImageFormat, u32, u32), ImageError> {
    let h = read_frame(bytes)?;
    Ok((h.format, h.width, h.height))
}

/// Refuses an image under [`MIN_SIDE`] pixels on either side ([`ImageError::TooSmall`]), as
/// [`Preprocessor::run`] does; for callers that check a header before queueing the work.
pub fn check_min_size(width: u32, height: u32) -> Result<(), ImageError> {
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(ImageError::TooSmall { width, height });
    }
    Ok(())
}

/// What the header says about the frame the decoder will decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Header {
    format: ImageFormat,
    width: u32,
    height: u32,
    /// Components (JPEG) or channels of the colour type (PNG).
    components: u8,
}

impl Header {
    /// Samples of a decoded frame of this size, as `jpeg-decoder` counts them against its limit.
    fn samples(&self) -> usize {
        (self.width as usize)
            .saturating_mul(self.height as usize)
            .saturating_mul(self.components as usize)
    }

    /// The error for a decoder that found another frame than this header.
    fn mismatch(&self, width: u32, height: u32, components: u32) -> ImageError {
        let format = match self.format {
            ImageFormat::Jpeg => "JPEG",
            ImageFormat::Png => "PNG",
        };
        ImageError::Decode {
            format,
            message: format!(
                "the decoder reads a {width}x{height} frame of {components} components where the \
                 header announces {}x{} of {} (a file that shows two sizes is refused)",
                self.width, self.height, self.components
            ),
        }
    }
}

/// [`read_header`] with the component count.
fn read_frame(bytes: &[u8]) -> Result<Header, ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty);
    }
    let format = ImageFormat::sniff(bytes).ok_or(ImageError::UnsupportedFormat)?;
    let (width, height, components) = match format {
        ImageFormat::Jpeg => jpeg_frame(bytes)?,
        ImageFormat::Png => png_frame(bytes)?,
    };
    if width == 0 || height == 0 {
        return Err(ImageError::ZeroSize);
    }
    if width as u64 * height as u64 > MAX_PIXELS {
        return Err(ImageError::TooLarge { width, height });
    }
    Ok(Header {
        format,
        width,
        height,
        components,
    })
}

/// Decodes a JPEG or PNG at full resolution to RGB (no resize), with the same header checks
/// (not [`MIN_SIDE`]).
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, ImageError> {
    let header = read_frame(bytes)?;
    match header.format {
        ImageFormat::Jpeg => decode_jpeg_scaled(bytes, &header, 1),
        ImageFormat::Png => decode_png(bytes, &header),
    }
}

/// Finds the frame header `jpeg-decoder` (0.3) will decode and returns its width, height and
/// component count, without entropy decoding.
///
/// The walk is the decoder's own (`Decoder::read_marker` and its segment parsers), because a
/// reader that walks differently can be shown one frame while the decoder decodes another (a
/// 1×1 frame for the check, 400 megapixels behind it for the decoder):
/// - between segments, any bytes up to the next `FF` are skipped (libjpeg tolerates such garbage
///   and so does `jpeg-decoder`); `FF` fill bytes before a marker are skipped; `FF 00` is not a
///   marker (stuffing) and the search goes on after it;
/// - DHT, DQT, DRI, COM and APPn segments are skipped by their length (which counts itself, so
///   at least 2; DRI's is 4), as the decoder consumes exactly that;
/// - the first SOFn is the frame (the decoder refuses a second one);
/// - any other marker before the frame (SOS, EOI, RSTn, DNL, DHP, EXP, DAC, TEM, JPG, JPGn,
///   reserved, a second SOI) is an error here as it is there.
fn jpeg_frame(bytes: &[u8]) -> Result<(u32, u32, u8), ImageError> {
    let bad = |m: &str| ImageError::Decode {
        format: "JPEG",
        message: m.to_string(),
    };
    let truncated = || bad("truncated before the frame header");
    // After SOI.
    let mut i = 2;
    loop {
        let marker = loop {
            while bytes.get(i).is_some_and(|&b| b != 0xFF) {
                i += 1;
            }
            while bytes.get(i) == Some(&0xFF) {
                i += 1;
            }
            match bytes.get(i) {
                None => return Err(truncated()),
                Some(0x00) => i += 1,
                Some(&m) => {
                    i += 1;
                    break m;
                }
            }
        };
        // `i` is at the segment length (for the markers that have one).
        let len = bytes
            .get(i..i + 2)
            .map(|l| u16::from_be_bytes([l[0], l[1]]) as usize);
        match marker {
            0xC0..=0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                // Lf P Y X Nf
                let (Some(len), Some(sof)) = (len, bytes.get(i..i + 8)) else {
                    return Err(bad("truncated frame header"));
                };
                if len < 8 {
                    return Err(bad("frame header too short"));
                }
                let h = u16::from_be_bytes([sof[3], sof[4]]) as u32;
                let w = u16::from_be_bytes([sof[5], sof[6]]) as u32;
                return Ok((w, h, sof[7]));
            }
            0xC4 | 0xDB | 0xDD | 0xFE | 0xE0..=0xEF => {
                let Some(len) = len else {
                    return Err(truncated());
                };
                if len < 2 || (marker == 0xDD && len != 4) {
                    return Err(bad("corrupt segment length"));
                }
                i += len;
                if i > bytes.len() {
                    return Err(truncated());
                }
            }
            0xD9 | 0xDA => return Err(bad("no frame header before the image data")),
            m => {
                return Err(ImageError::Decode {
                    format: "JPEG",
                    message: format!("marker {m:#04X} before the frame header"),
                });
            }
        }
    }
}

/// Reads the IHDR chunk of a PNG (width, height, channels of the colour type): the first chunk,
/// where the `png` crate requires it.
fn png_frame(bytes: &[u8]) -> Result<(u32, u32, u8), ImageError> {
    if bytes.len() < 26 || &bytes[12..16] != b"IHDR" {
        return Err(ImageError::Decode {
            format: "PNG",
            message: "truncated or missing IHDR header".into(),
        });
    }
    let w = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
    let h = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
    // Colour type: 0 gray, 2 RGB, 3 indexed, 4 gray + alpha, 6 RGBA; others are refused by the
    // decoder (counted as 4 here, the most a decoded pixel has).
    let channels = match bytes[25] {
        0 | 3 => 1,
        4 => 2,
        2 => 3,
        _ => 4,
    };
    Ok((w, h, channels))
}

/// Bytes the `png` decoder may allocate for metadata (ICC profile, EXIF, text chunks) on top of
/// its row buffers; more is refused (a compressed text or ICC chunk can inflate without bound).
const PNG_METADATA_BYTES: usize = 16 << 20;

/// Decodes a PNG whose IHDR is `header`.
///
/// The decoder's limit covers what it allocates itself: its row buffers (two rows of at most
/// 8 bytes per pixel, 16-bit RGBA) and [`PNG_METADATA_BYTES`] of metadata. The output buffer is
/// ours, sized from the decoder's header, which must be ours.
fn decode_png(bytes: &[u8], header: &Header) -> Result<RgbImage, ImageError> {
    let err = |e: png::DecodingError| ImageError::Decode {
        format: "PNG",
        message: e.to_string(),
    };
    let row = (header.width as usize).saturating_mul(8).saturating_add(1);
    let limits = png::Limits {
        bytes: row.saturating_mul(2).saturating_add(PNG_METADATA_BYTES),
    };
    let mut dec = png::Decoder::new_with_limits(Cursor::new(bytes), limits);
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(err)?;
    let (iw, ih) = reader.info().size();
    if (iw, ih) != (header.width, header.height) {
        let channels = reader.info().color_type.samples() as u32;
        return Err(header.mismatch(iw, ih, channels));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ImageError::Decode {
            format: "PNG",
            message: "image too large for this platform".into(),
        })?;
    // EXPAND and STRIP_16 leave at most 4 bytes per pixel (RGBA, 8 bits).
    if size as u64 > 4 * iw as u64 * ih as u64 + ih as u64 {
        return Err(ImageError::Decode {
            format: "PNG",
            message: format!("decoded size of {size} bytes is more than {iw}x{ih} pixels need"),
        });
    }
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(err)?;
    let (w, h) = (frame.width, frame.height);
    let n = w as usize * h as usize;
    buf.truncate(frame.buffer_size());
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
        // Already RGB: the buffer itself, not a copy.
        3 => buf,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg_64x48() -> Vec<u8> {
        let data: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut buf = Vec::new();
        jpeg_encoder::Encoder::new(&mut buf, 90)
            .encode(&data, 64, 48, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        buf
    }

    fn is_mismatch(r: Result<RgbImage, ImageError>) -> bool {
        matches!(r, Err(ImageError::Decode { message, .. }) if message.contains("two sizes"))
    }

    #[test]
    fn a_decoder_reading_another_frame_than_the_header_is_refused_before_decoding() {
        let bytes = jpeg_64x48();
        let header = read_frame(&bytes).unwrap();
        assert_eq!(
            (header.width, header.height, header.components),
            (64, 48, 3)
        );
        assert_eq!(header.samples(), 64 * 48 * 3);
        assert!(decode_jpeg_scaled(&bytes, &header, 1).is_ok());
        // Headers that a reader walking differently from the decoder could have found.
        for lying in [
            Header {
                width: 1,
                height: 1,
                ..header
            },
            Header {
                components: 1,
                ..header
            },
        ] {
            assert!(is_mismatch(decode_jpeg_scaled(&bytes, &lying, 1)));
            assert!(is_mismatch(decode_jpeg_scaled(&bytes, &lying, 2)));
        }
        // The fast decoder refuses a frame other than the expected one, and the preprocessing then
        // refuses through jpeg-decoder.
        assert!(matches!(
            crate::jpeg_dc::decode_scaled_frame(&bytes, 2, Some((128, 96))),
            Err(crate::jpeg_dc::DcError::Corrupt(_))
        ));
        assert!(crate::jpeg_dc::decode_scaled_frame(&bytes, 2, Some((64, 48))).is_ok());
        let pre = Preprocessor::new(16, 12, ResizePolicy::Stretch);
        let bigger = Header {
            width: 128,
            height: 96,
            ..header
        };
        assert!(matches!(
            pre.decode_jpeg(&bytes, &bigger),
            Err(ImageError::Decode { .. })
        ));
        assert!(pre.decode_jpeg(&bytes, &header).unwrap().1);
    }

    #[test]
    fn a_png_decoder_reading_another_size_than_the_header_is_refused() {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, 20, 10);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().unwrap();
            writer.write_image_data(&[9; 20 * 10 * 3]).unwrap();
        }
        let header = read_frame(&bytes).unwrap();
        assert_eq!(
            (header.width, header.height, header.components),
            (20, 10, 3)
        );
        assert_eq!(decode_png(&bytes, &header).unwrap().data, vec![9; 600]);
        let lying = Header {
            width: 2,
            height: 1,
            ..header
        };
        assert!(is_mismatch(decode_png(&bytes, &lying)));
    }
}
