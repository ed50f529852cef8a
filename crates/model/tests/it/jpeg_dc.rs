//! The fast 1/8-scale JPEG decoder (`jpeg_dc`) against independent computations:
//! block means of a full-resolution `jpeg-decoder` decode, `jpeg-decoder`'s own 1/8-scale decode,
//! and the preprocessing tensor of the old path; plus truncated, corrupted and odd input.

use crate::common;

use squeezepose_model::jpeg_dc::{self, DcError};
use squeezepose_model::preprocess::decode_rgb;
use squeezepose_model::{Preprocessor, ResizePolicy, RgbImage};

use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

/// A photo-like test image: smooth gradients, texture at several scales, hard-edged shapes and
/// pixel noise (deterministic for a seed).
fn photo(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = common::Rng::new(seed);
    let rects: Vec<[f32; 7]> = (0..12)
        .map(|_| {
            [
                rng.range(0.0, w as f32),
                rng.range(0.0, h as f32),
                rng.range(10.0, w as f32 / 3.0),
                rng.range(10.0, h as f32 / 3.0),
                rng.range(20.0, 235.0),
                rng.range(20.0, 235.0),
                rng.range(20.0, 235.0),
            ]
        })
        .collect();
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            let texture = 25.0 * (0.11 * x as f32 + 0.07 * y as f32).sin()
                + 15.0 * (0.031 * x as f32 - 0.043 * y as f32).cos()
                + 10.0 * (0.5 * x as f32).sin() * (0.37 * y as f32).cos();
            let mut px = [
                60.0 + 120.0 * fx + texture,
                80.0 + 100.0 * fy + 0.6 * texture,
                128.0 + 70.0 * (6.0 * fx + 3.0 * fy).sin() - 0.4 * texture,
            ];
            for r in &rects {
                if (x as f32) >= r[0]
                    && (x as f32) < r[0] + r[2]
                    && (y as f32) >= r[1]
                    && (y as f32) < r[1] + r[3]
                {
                    px = [r[4], r[5], r[6]];
                }
            }
            for v in px {
                data.push((v + rng.range(-6.0, 6.0)).clamp(0.0, 255.0) as u8);
            }
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

/// Flat areas with sparse dots and thin lines: blocks with long zero runs between coefficients (the
/// ZRL symbol) and many end-of-block-only blocks.
fn sparse(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = common::Rng::new(seed);
    let mut data = vec![0u8; (w * h * 3) as usize];
    for y in 0..h {
        for x in 0..w {
            let i = ((y * w + x) * 3) as usize;
            let base = if x < w / 2 {
                [90, 100, 110]
            } else {
                [200, 60, 40]
            };
            let dot = rng.next_u64().is_multiple_of(97) || (x + 2 * y).is_multiple_of(71);
            let px = if dot { [220, 210, 120] } else { base };
            data[i..i + 3].copy_from_slice(&px);
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

#[derive(Clone, Copy, Debug)]
struct Enc {
    sampling: SamplingFactor,
    gray: bool,
    restart: u16,
    optimized: bool,
    quality: u8,
}

fn encode(img: &RgbImage, e: Enc) -> Vec<u8> {
    let mut buf = Vec::new();
    let mut enc = Encoder::new(&mut buf, e.quality);
    enc.set_sampling_factor(e.sampling);
    enc.set_optimized_huffman_tables(e.optimized);
    if e.restart > 0 {
        enc.set_restart_interval(e.restart);
    }
    if e.gray {
        let luma: Vec<u8> = img
            .data
            .chunks_exact(3)
            .map(|p| ((p[0] as u32 * 77 + p[1] as u32 * 150 + p[2] as u32 * 29) >> 8) as u8)
            .collect();
        enc.encode(&luma, img.width as u16, img.height as u16, ColorType::Luma)
            .unwrap();
    } else {
        enc.encode(
            &img.data,
            img.width as u16,
            img.height as u16,
            ColorType::Rgb,
        )
        .unwrap();
    }
    buf
}

/// Mean of each 8×8 block (partial blocks at the right and bottom: the pixels that exist).
fn block_means(img: &RgbImage) -> Vec<f64> {
    cell_means(img, 8)
}

/// Mean of each `d×d` cell (partial cells at the right and bottom: the pixels that exist).
fn cell_means(img: &RgbImage, d: usize) -> Vec<f64> {
    let (w, h) = (img.width as usize, img.height as usize);
    let (bw, bh) = (w.div_ceil(d), h.div_ceil(d));
    let mut sums = vec![0f64; bw * bh * 3];
    let mut counts = vec![0f64; bw * bh];
    for y in 0..h {
        for x in 0..w {
            let b = (y / d) * bw + x / d;
            counts[b] += 1.0;
            for c in 0..3 {
                sums[b * 3 + c] += img.data[(y * w + x) * 3 + c] as f64;
            }
        }
    }
    sums.iter()
        .enumerate()
        .map(|(i, s)| s / counts[i / 3])
        .collect()
}

/// (mean, max) absolute difference between two equally long sample sequences.
fn diff(a: impl IntoIterator<Item = f64>, b: impl IntoIterator<Item = f64>) -> (f64, f64) {
    let (mut sum, mut max, mut n) = (0.0, 0f64, 0usize);
    for (x, y) in a.into_iter().zip(b) {
        let d = (x - y).abs();
        sum += d;
        max = max.max(d);
        n += 1;
    }
    assert!(n > 0);
    (sum / n as f64, max)
}

/// jpeg-decoder's own 1/8-scale decode, as RGB (the path the fast decoder replaces).
fn jpeg_decoder_eighth(bytes: &[u8]) -> RgbImage {
    let mut dec = jpeg_decoder::Decoder::new(bytes);
    dec.read_info().unwrap();
    let info = dec.info().unwrap();
    let (w, h) = (info.width.div_ceil(8), info.height.div_ceil(8));
    dec.scale(w, h).unwrap();
    let px = dec.decode().unwrap();
    let info = dec.info().unwrap();
    assert_eq!((info.width, info.height), (w, h));
    let data = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => px,
        jpeg_decoder::PixelFormat::L8 => px.iter().flat_map(|&v| [v, v, v]).collect(),
        other => panic!("unexpected {other:?}"),
    };
    RgbImage {
        width: w as u32,
        height: h as u32,
        data,
    }
}

fn configs() -> Vec<(&'static str, Enc)> {
    let base = Enc {
        sampling: SamplingFactor::R_4_2_0,
        gray: false,
        restart: 0,
        optimized: false,
        quality: 90,
    };
    vec![
        (
            "4:4:4",
            Enc {
                sampling: SamplingFactor::R_4_4_4,
                ..base
            },
        ),
        ("4:2:0", base),
        (
            "4:2:2",
            Enc {
                sampling: SamplingFactor::R_4_2_2,
                ..base
            },
        ),
        (
            "4:4:0",
            Enc {
                sampling: SamplingFactor::R_4_4_0,
                ..base
            },
        ),
        (
            "4:1:1 (generic upsampling)",
            Enc {
                sampling: SamplingFactor::R_4_1_1,
                ..base
            },
        ),
        (
            "grayscale",
            Enc {
                gray: true,
                sampling: SamplingFactor::R_4_4_4,
                ..base
            },
        ),
        ("4:2:0 restart 1", Enc { restart: 1, ..base }),
        ("4:2:0 restart 7", Enc { restart: 7, ..base }),
        (
            "4:4:4 restart 5",
            Enc {
                sampling: SamplingFactor::R_4_4_4,
                restart: 5,
                ..base
            },
        ),
        (
            "grayscale restart 3",
            Enc {
                gray: true,
                sampling: SamplingFactor::R_4_4_4,
                restart: 3,
                ..base
            },
        ),
        (
            "4:2:0 optimized Huffman",
            Enc {
                optimized: true,
                ..base
            },
        ),
        (
            "4:2:2 optimized Huffman restart 2",
            Enc {
                sampling: SamplingFactor::R_4_2_2,
                optimized: true,
                restart: 2,
                ..base
            },
        ),
        (
            "4:2:0 quality 100",
            Enc {
                quality: 100,
                ..base
            },
        ),
        (
            "4:2:0 quality 40",
            Enc {
                quality: 40,
                ..base
            },
        ),
    ]
}

fn is_subsampled(name: &str) -> bool {
    !(name.starts_with("4:4:4") || name.starts_with("grayscale"))
}

#[test]
fn pixels_match_the_cell_means_of_a_full_decode_at_every_scale() {
    // What a 1/d-scale decode should give: the mean of each d×d cell of the full-resolution image
    // (jpeg-decoder, full IDCT and upsampling). Sizes that are not multiples of the MCU, so
    // partial MCUs and edge blocks are covered.
    let images = [photo(517, 389, 7), sparse(517, 389, 8)];
    for d in [8u32, 4, 2] {
        for ((name, e), img) in configs()
            .into_iter()
            .flat_map(|c| images.iter().map(move |img| (c, img)))
            // jpeg-encoder 0.7.1 panics building optimized tables for the sparse image ("Got zero
            // size code").
            .filter(|((_, e), img)| !(e.optimized && std::ptr::eq(*img, &images[1])))
        {
            let bytes = encode(img, e);
            if e.restart > 0 {
                assert!(
                    bytes.windows(2).any(|w| w == [0xFF, 0xD0])
                        && bytes.windows(2).any(|w| w == [0xFF, 0xD7]),
                    "{name}: the encoder wrote no restart markers"
                );
            }
            let ours = match jpeg_dc::decode_scaled(&bytes, d) {
                Ok(image) => image,
                // 4:1:1 chroma would need 16 pixels per block across at 1/2 scale.
                Err(DcError::Unsupported(_)) if d == 2 && name.starts_with("4:1:1") => continue,
                Err(err) => panic!("{name} at 1/{d}: {err}"),
            };
            let (ow, oh) = (517u32.div_ceil(d), 389u32.div_ceil(d));
            assert_eq!((ours.width, ours.height), (ow, oh), "{name} at 1/{d}");
            let means = cell_means(&decode_rgb(&bytes).unwrap(), d as usize);
            let (mean, _) = diff(ours.data.iter().map(|&v| v as f64), means.iter().copied());
            // Luma alone: full resolution in every layout, so no chroma interpolation in it.
            let luma = |p: &[f64]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
            let ours_f: Vec<f64> = ours.data.iter().map(|&v| v as f64).collect();
            let (luma_mean, _) = diff(
                ours_f.chunks_exact(3).map(luma),
                means.chunks_exact(3).map(luma),
            );
            // The maximum over interior cells (edge blocks hold the encoder's padding in their DCT).
            let interior = |i: &usize| {
                let (x, y) = ((i / 3) as u32 % ow, (i / 3) as u32 / ow);
                (x + 1) * d <= 512 && (y + 1) * d <= 384
            };
            let (_, max) = diff(
                ours.data
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| interior(i))
                    .map(|(_, &v)| v as f64),
                means
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| interior(i))
                    .map(|(_, &v)| v),
            );
            println!(
                "1/{d} {name}: {} bytes, |ours - cell mean| mean {mean:.3} max {max:.1}, luma mean {luma_mean:.3}",
                bytes.len()
            );
            assert!(
                luma_mean <= 0.6,
                "{name} at 1/{d}: mean luma |ours - cell mean| = {luma_mean}"
            );
            // Subsampled chroma: the cell means of the chroma block against the means of the full
            // decode's interpolated chroma (jpeg-decoder's triangle filter), which differ at sharp
            // colour edges (OpenCV's IMREAD_REDUCED_COLOR_8 shows the same), the more the smaller
            // the cells: at 1/2 scale of 4:2:0 each output pixel is one chroma sample, exact, where
            // the reference blurs it with its neighbours.
            let (mean_limit, max_limit) = match (is_subsampled(name), d) {
                (false, _) => (0.8, 4.0),
                (true, 8) => (0.8, 12.0),
                (true, 4) => (1.0, 24.0),
                (true, _) => (2.5, 64.0),
            };
            assert!(
                mean <= mean_limit,
                "{name} at 1/{d}: mean |ours - cell mean| = {mean}"
            );
            assert!(
                max <= max_limit,
                "{name} at 1/{d}: max |ours - cell mean| = {max}"
            );
        }
    }
}

#[test]
fn pixels_match_or_beat_jpeg_decoders_eighth_scale_decode() {
    // Without subsampling jpeg-decoder computes the same (the DC term of each block) up to rounding:
    // libjpeg rounds `DC·Q₀/8`, jpeg-decoder truncates, and its SIMD colour conversion differs in
    // the last bit. With subsampling jpeg-decoder upsamples the chroma DC terms, we take the chroma
    // detail from the coefficients: at least as close to the full decode's block means.
    let img = photo(301, 203, 11);
    for (name, e) in configs() {
        let bytes = encode(&img, e);
        let ours = jpeg_dc::decode(&bytes).unwrap();
        let reference = jpeg_decoder_eighth(&bytes);
        assert_eq!(
            (ours.width, ours.height),
            (reference.width, reference.height),
            "{name}"
        );
        let (mean, max) = diff(
            ours.data.iter().map(|&v| v as f64),
            reference.data.iter().map(|&v| v as f64),
        );
        let means = block_means(&decode_rgb(&bytes).unwrap());
        let (ours_err, _) = diff(ours.data.iter().map(|&v| v as f64), means.iter().copied());
        let (their_err, _) = diff(
            reference.data.iter().map(|&v| v as f64),
            means.iter().copied(),
        );
        println!(
            "{name}: |ours - jpeg-decoder 1/8| mean {mean:.3} max {max}; |· - block mean| ours {ours_err:.3}, jpeg-decoder {their_err:.3}"
        );
        if is_subsampled(name) {
            assert!(ours_err <= their_err, "{name}: {ours_err} > {their_err}");
        } else {
            assert!(mean <= 1.5 && max <= 4.0, "{name}: mean {mean} max {max}");
        }
    }
}

#[test]
fn preprocessing_a_big_jpeg_takes_the_dct_path_and_agrees_with_the_old_path() {
    let img = photo(4000, 2250, 3);
    let bytes = encode(&img, configs()[1].1);
    let pre = Preprocessor::new(224, 224, ResizePolicy::CoverCenterCrop);
    let mut fast = vec![0.0; pre.tensor_len()];
    let info = pre.run_into(&bytes, &mut fast).unwrap();
    assert!(info.fast_jpeg, "the DCT-domain decoder was not used");
    assert_eq!(info.decoded, (500, 282));
    // The old path: jpeg-decoder at 1/8, then the same resize, crop and normalization.
    let old = pre.run_rgb(&jpeg_decoder_eighth(&bytes)).unwrap();
    // The ideal: block means of the full-resolution decode, then the same.
    let full = decode_rgb(&bytes).unwrap();
    let means = block_means(&full);
    let ideal = pre
        .run_rgb(&RgbImage {
            width: 500,
            height: 282,
            data: means.iter().map(|&m| m.round() as u8).collect(),
        })
        .unwrap();
    let f64s = |t: &[f32]| t.iter().map(|&v| v as f64).collect::<Vec<_>>();
    let (mean, max) = diff(f64s(&fast), f64s(&old));
    let (fast_err, _) = diff(f64s(&fast), f64s(&ideal));
    let (old_err, _) = diff(f64s(&old), f64s(&ideal));
    // One 8-bit level is 1/(255·0.229) ≈ 0.017 in normalized units for red (0.0175, 0.0174 for
    // green and blue). The old path's chroma is the upsampled DC of each 16×16 chroma block, so it
    // differs from the new one by tens of levels at colour edges of the texture; the new path is
    // the closer to the ideal.
    println!(
        "tensor |new - old|: mean {mean:.5} max {max:.5}; |· - ideal| new {fast_err:.5} old {old_err:.5}"
    );
    assert!(mean <= 0.06, "mean {mean}");
    assert!(max <= 2.0, "max {max}");
    assert!(
        fast_err * 3.0 <= old_err,
        "new path not clearly closer to the ideal: {fast_err} vs {old_err}"
    );
    assert!(
        fast_err <= 0.012,
        "mean |new - ideal| = {fast_err} (0.7 levels)"
    );
    // Luma is the DC term in both paths: equal up to the rounding of DC·Q₀/8 (the old path
    // truncates) and of the colour conversions.
    let luma = |t: &[f32], i: usize| {
        let plane = t.len() / 3;
        let level = |c: usize| {
            (t[c * plane + i] * squeezepose_model::IMAGENET_STD[c]
                + squeezepose_model::IMAGENET_MEAN[c]) as f64
                * 255.0
        };
        0.299 * level(0) + 0.587 * level(1) + 0.114 * level(2)
    };
    let n = fast.len() / 3;
    let (luma_mean, luma_max) = diff(
        (0..n).map(|i| luma(&fast, i)),
        (0..n).map(|i| luma(&old, i)),
    );
    println!("luma |new - old|: mean {luma_mean:.3} max {luma_max:.3} levels");
    assert!(
        luma_mean <= 0.75 && luma_max <= 3.0,
        "luma: mean {luma_mean} max {luma_max}"
    );
}

#[test]
fn preprocessing_a_vga_jpeg_takes_the_dct_path_at_half_scale() {
    // 640×480 for a 224×224 model: 480/224 ≥ 2, so a 1/2-scale decode (320×240) is enough.
    let img = photo(640, 480, 5);
    let pre = Preprocessor::new(224, 224, ResizePolicy::CoverCenterCrop);
    for (name, e) in [configs()[0], configs()[1]] {
        let bytes = encode(&img, e);
        let mut fast = vec![0.0; pre.tensor_len()];
        let info = pre.run_into(&bytes, &mut fast).unwrap();
        assert!(
            info.fast_jpeg,
            "{name}: the DCT-domain decoder was not used"
        );
        assert_eq!(info.decoded, (320, 240), "{name}");
        // The ideal: 2×2 means of the full-resolution decode, then the same resize and crop.
        let means = cell_means(&decode_rgb(&bytes).unwrap(), 2);
        let ideal = pre
            .run_rgb(&RgbImage {
                width: 320,
                height: 240,
                data: means.iter().map(|&m| m.round() as u8).collect(),
            })
            .unwrap();
        let f64s = |t: &[f32]| t.iter().map(|&v| v as f64).collect::<Vec<_>>();
        let (err, max) = diff(f64s(&fast), f64s(&ideal));
        println!("{name}: tensor |fast - ideal| mean {err:.5} max {max:.5}");
        // 0.017 is one 8-bit level in normalized units; the ideal's chroma is interpolated.
        assert!(err <= 0.02, "{name}: mean |fast - ideal| = {err}");
    }
}

#[test]
fn unsupported_variants_fall_back_to_jpeg_decoder() {
    let img = photo(640, 480, 5);
    let mut buf = Vec::new();
    let mut enc = Encoder::new(&mut buf, 90);
    enc.set_progressive(true);
    enc.encode(&img.data, 640, 480, ColorType::Rgb).unwrap();
    assert!(matches!(
        jpeg_dc::decode(&buf),
        Err(DcError::Unsupported(_))
    ));
    let pre = Preprocessor::new(64, 48, ResizePolicy::CoverCenterCrop);
    let mut out = vec![0.0; pre.tensor_len()];
    let info = pre.run_into(&buf, &mut out).unwrap();
    assert!(!info.fast_jpeg);
    assert_eq!(info.decoded, (80, 60));
    // CMYK: four components.
    let cmyk: Vec<u8> = img
        .data
        .chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 30])
        .collect();
    let mut buf = Vec::new();
    Encoder::new(&mut buf, 90)
        .encode(&cmyk, 640, 480, ColorType::Cmyk)
        .unwrap();
    assert!(matches!(
        jpeg_dc::decode(&buf),
        Err(DcError::Unsupported(_))
    ));
    let info = pre.run_into(&buf, &mut out).unwrap();
    assert!(!info.fast_jpeg);
    // A JPEG at 1/2 scale takes the fast path; one that needs every pixel does not.
    let small = encode(&photo(200, 150, 6), configs()[1].1);
    let info = pre.run_into(&small, &mut out).unwrap();
    assert!(info.fast_jpeg);
    assert_eq!(info.decoded, (100, 75));
    let full = encode(&photo(100, 75, 6), configs()[1].1);
    let info = pre.run_into(&full, &mut out).unwrap();
    assert!(!info.fast_jpeg);
    assert_eq!(info.decoded, (100, 75));
}

/// Rewrites the component ids of the frame and scan headers.
fn set_component_ids(bytes: &mut [u8], ids: [u8; 3]) {
    let mut i = 2;
    while i + 4 < bytes.len() {
        assert_eq!(bytes[i], 0xFF);
        let marker = bytes[i + 1];
        let len = u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]) as usize;
        match marker {
            0xC0 => {
                for (k, id) in ids.iter().enumerate() {
                    bytes[i + 10 + 3 * k] = *id;
                }
            }
            0xDA => {
                for (k, id) in ids.iter().enumerate() {
                    bytes[i + 5 + 2 * k] = *id;
                }
                return;
            }
            _ => {}
        }
        i += 2 + len;
    }
    panic!("no scan header");
}

#[test]
fn component_ids_choose_the_colour_transform_as_jpeg_decoder_does() {
    let img = photo(160, 120, 8);
    let mut bytes = encode(&img, configs()[0].1);
    let ycc = jpeg_dc::decode(&bytes).unwrap();
    // Ids 'R','G','B': the samples are RGB, not YCbCr.
    set_component_ids(&mut bytes, [82, 71, 66]);
    let rgb = jpeg_dc::decode(&bytes).unwrap();
    let reference = jpeg_decoder_eighth(&bytes);
    let (mean, max) = diff(
        rgb.data.iter().map(|&v| v as f64),
        reference.data.iter().map(|&v| v as f64),
    );
    // Rounding of DC·Q₀/8 only (no colour conversion): off by one about half the time.
    assert!(mean <= 0.75 && max <= 1.0, "RGB ids: mean {mean} max {max}");
    let (mean_ycc, _) = diff(
        rgb.data.iter().map(|&v| v as f64),
        ycc.data.iter().map(|&v| v as f64),
    );
    assert!(mean_ycc > 10.0, "the transform did not change: {mean_ycc}");
    // Big-gamut YCbCr (ids 1, 34, 35) is not handled.
    set_component_ids(&mut bytes, [1, 34, 35]);
    assert!(matches!(
        jpeg_dc::decode(&bytes),
        Err(DcError::Unsupported(_))
    ));
}

/// Every outcome is an error or an image of the announced size; never a panic or a hang.
fn check_no_panic(bytes: &[u8], what: &str) {
    if let Ok(img) = jpeg_dc::decode(bytes) {
        assert_eq!(
            img.data.len(),
            img.width as usize * img.height as usize * 3,
            "{what}"
        );
    }
    let pre = Preprocessor::new(32, 32, ResizePolicy::CoverCenterCrop);
    let _ = pre.run(bytes);
}

#[test]
fn truncated_corrupt_and_empty_input_give_an_error_or_an_image() {
    let img = photo(400, 300, 9);
    let samples = [
        encode(&img, configs()[1].1),
        encode(&img, configs()[6].1),
        encode(&img, configs()[9].1),
        encode(&img, configs()[11].1),
    ];
    for (s, bytes) in samples.iter().enumerate() {
        assert!(jpeg_dc::decode(bytes).is_ok());
        // Truncation at every length in the headers and at many lengths in the data.
        let header_end = bytes.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap() + 20;
        let step = (bytes.len() / 97).max(1);
        let lengths = (0..header_end).chain((header_end..bytes.len()).step_by(step));
        for len in lengths {
            let cut = &bytes[..len];
            let r = jpeg_dc::decode(cut);
            // Cut inside the entropy-coded data: truncated, never an image.
            if len > header_end && len + 2 < bytes.len() {
                assert!(
                    r.is_err(),
                    "sample {s} cut at {len} of {} decoded",
                    bytes.len()
                );
            }
            check_no_panic(cut, &format!("sample {s} cut at {len}"));
        }
        // Random byte flips, seeded.
        let mut rng = common::Rng::new(1000 + s as u64);
        for round in 0..300 {
            let mut bad = bytes.clone();
            let flips = 1 + (rng.next_u64() % 8) as usize;
            for _ in 0..flips {
                // Mostly in the entropy data, sometimes in the headers.
                let at = if rng.next_u64().is_multiple_of(4) {
                    (rng.next_u64() as usize) % header_end
                } else {
                    header_end + (rng.next_u64() as usize) % (bad.len() - header_end)
                };
                bad[at] = rng.next_u64() as u8;
            }
            check_no_panic(&bad, &format!("sample {s} flip round {round}"));
        }
        // Stretches of the data replaced by 0xFF or zeros.
        for (fill, at) in [(0xFFu8, 0.3), (0x00, 0.5), (0xFF, 0.9)] {
            let mut bad = bytes.clone();
            let start = header_end + ((bad.len() - header_end) as f64 * at) as usize;
            let end = (start + 64).min(bad.len());
            bad[start..end].fill(fill);
            check_no_panic(&bad, &format!("sample {s} filled {fill:#x} at {at}"));
        }
    }
    for junk in [
        &[][..],
        &[0xFF, 0xD8][..],
        &[0xFF, 0xD8, 0xFF][..],
        &[0xFF, 0xD8, 0xFF, 0xD9][..],
        &[0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x02][..],
        &[0u8; 64][..],
        b"not a jpeg at all",
    ] {
        assert!(jpeg_dc::decode(junk).is_err(), "{junk:?}");
        check_no_panic(junk, "junk");
    }
    let mut rng = common::Rng::new(77);
    for _ in 0..50 {
        let mut junk = vec![0xFF, 0xD8];
        junk.extend((0..rng.next_u64() % 4096).map(|_| rng.next_u64() as u8));
        check_no_panic(&junk, "random bytes after SOI");
    }
}

#[test]
fn a_frame_whose_data_stops_early_is_an_error_not_an_endless_zero_fill() {
    // A big frame (10000×10000 announced) with the data of a 64×64 image: the decoder must stop at
    // the first overrun instead of zero-filling 2.3 million blocks.
    let img = photo(64, 64, 10);
    let mut bytes = encode(&img, configs()[1].1);
    let sof = bytes.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    bytes[sof + 5..sof + 9].copy_from_slice(&[0x27, 0x10, 0x27, 0x10]);
    let t = std::time::Instant::now();
    assert!(matches!(jpeg_dc::decode(&bytes), Err(DcError::Corrupt(_))));
    assert!(t.elapsed().as_secs_f64() < 0.5, "took {:?}", t.elapsed());
    // Over the pixel limit: refused from the header.
    bytes[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
    assert!(matches!(jpeg_dc::decode(&bytes), Err(DcError::Corrupt(_))));
}

/// Writes `img` as an 8-bit RGB PNG.
fn write_png(path: &std::path::Path, img: &RgbImage) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut enc = png::Encoder::new(file, img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&img.data)
        .unwrap();
}

/// Reads an 8-bit RGB PNG.
fn read_png(path: &std::path::Path) -> RgbImage {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut data = vec![0; reader.output_buffer_size().unwrap()];
    let frame = reader.next_frame(&mut data).unwrap();
    assert_eq!(frame.color_type, png::ColorType::Rgb);
    data.truncate(frame.buffer_size());
    RgbImage {
        width: frame.width,
        height: frame.height,
        data,
    }
}

#[test]
fn files_from_libjpeg_turbo_decode_like_opencvs_reduced_8() {
    // An independent encoder (libjpeg-turbo through OpenCV, restart markers included) and the
    // anchor of the benchmark: OpenCV's IMREAD_REDUCED_COLOR_8 of the same file.
    let Some(py) = common::bench_py("files_from_libjpeg_turbo_decode_like_opencvs_reduced_8")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    write_png(&dir.path().join("src.png"), &photo(1203, 677, 12));
    let script = r#"
import sys, cv2
d = sys.argv[1]
im = cv2.imread(d + "/src.png")
S = cv2.IMWRITE_JPEG_SAMPLING_FACTOR
cases = {
    "420_rst": (im, [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_RST_INTERVAL, 4]),
    "422": (im, [cv2.IMWRITE_JPEG_QUALITY, 85, S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]),
    "444_rst": (im, [cv2.IMWRITE_JPEG_QUALITY, 75, S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, cv2.IMWRITE_JPEG_RST_INTERVAL, 1]),
    "gray": (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), [cv2.IMWRITE_JPEG_QUALITY, 95]),
}
for name, (img, params) in cases.items():
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    open(f"{d}/{name}.jpg", "wb").write(buf.tobytes())
    cv2.imwrite(f"{d}/{name}_r8.png", cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_8))
    cv2.imwrite(f"{d}/{name}_full.png", cv2.imdecode(buf, cv2.IMREAD_COLOR))
"#;
    let status = std::process::Command::new(py)
        .arg("-c")
        .arg(script)
        .arg(dir.path())
        .status()
        .unwrap();
    assert!(status.success(), "the OpenCV script failed");
    for name in ["420_rst", "422", "444_rst", "gray"] {
        let bytes = std::fs::read(dir.path().join(format!("{name}.jpg"))).unwrap();
        if name.ends_with("rst") {
            assert!(
                bytes.windows(2).any(|w| w == [0xFF, 0xD1]),
                "{name}: no restart markers"
            );
        }
        let ours = jpeg_dc::decode(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        let opencv = read_png(&dir.path().join(format!("{name}_r8.png")));
        assert_eq!(
            (ours.width, ours.height),
            (opencv.width, opencv.height),
            "{name}"
        );
        let (mean, max) = diff(
            ours.data.iter().map(|&v| v as f64),
            opencv.data.iter().map(|&v| v as f64),
        );
        let means = block_means(&read_png(&dir.path().join(format!("{name}_full.png"))));
        let (ours_err, _) = diff(ours.data.iter().map(|&v| v as f64), means.iter().copied());
        let (opencv_err, _) = diff(opencv.data.iter().map(|&v| v as f64), means.iter().copied());
        println!(
            "{name}: {} bytes, |ours - OpenCV reduced 8| mean {mean:.4} max {max}; |· - OpenCV full decode block means| ours {ours_err:.3} OpenCV {opencv_err:.3}",
            bytes.len()
        );
        match name {
            // Both compute the rounded DC term and libjpeg's colour conversion.
            "444_rst" | "gray" => {
                assert!(mean <= 0.01 && max <= 1.0, "{name}: mean {mean} max {max}")
            }
            // The same 2×2 reduced IDCT of the chroma, up to float vs. fixed-point rounding.
            "420_rst" => assert!(mean <= 0.1 && max <= 3.0, "{name}: mean {mean} max {max}"),
            // libjpeg scales a component's IDCT by the same factor on both axes, so for 4:2:2 it
            // takes the chroma DC and replicates it; we take the 2×1 reduced IDCT: closer.
            _ => assert!(ours_err < opencv_err, "{name}: {ours_err} vs {opencv_err}"),
        }
        assert!(
            ours_err <= 0.8,
            "{name}: mean |ours - block mean| {ours_err}"
        );
    }
}

/// Paired timing of the fast path against the old one (jpeg-decoder at 1/8) on `$JPEG_DC_BENCH`
/// (or a generated 4000×2250 photo): `cargo test --release -p squeezepose-model --test jpeg_dc --
/// --ignored --nocapture timing`.
#[test]
#[ignore = "timing, run by hand in release"]
fn timing_against_jpeg_decoder() {
    let bytes = match std::env::var_os("JPEG_DC_BENCH") {
        Some(path) => std::fs::read(path).unwrap(),
        None => encode(&photo(4000, 2250, 3), configs()[1].1),
    };
    let pre = Preprocessor::new(224, 224, ResizePolicy::CoverCenterCrop);
    let mut out = vec![0.0; pre.tensor_len()];
    let time = |f: &mut dyn FnMut()| {
        let t = std::time::Instant::now();
        f();
        t.elapsed().as_secs_f64() * 1e3
    };
    let (mut fast, mut old, mut decode) = (vec![], vec![], vec![]);
    for _ in 0..30 {
        fast.push(time(&mut || {
            assert!(pre.run_into(&bytes, &mut out).unwrap().fast_jpeg)
        }));
        old.push(time(&mut || {
            pre.run_rgb(&jpeg_decoder_eighth(&bytes)).unwrap();
        }));
        decode.push(time(&mut || {
            jpeg_dc::decode(&bytes).unwrap();
        }));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "{} bytes: preprocess median {:.2} ms (decode alone {:.2} ms); old path (jpeg-decoder 1/8 + same resize) {:.2} ms",
        bytes.len(),
        median(&mut fast),
        median(&mut decode),
        median(&mut old)
    );
    // 640×480 for the same model: the 1/2-scale paths.
    let vga = match std::env::var_os("JPEG_DC_BENCH_VGA") {
        Some(path) => std::fs::read(path).unwrap(),
        None => encode(&photo(640, 480, 5), configs()[1].1),
    };
    let (mut fast, mut old, mut decode) = (vec![], vec![], vec![]);
    for _ in 0..200 {
        fast.push(time(&mut || {
            assert!(pre.run_into(&vga, &mut out).unwrap().fast_jpeg)
        }));
        decode.push(time(&mut || {
            jpeg_dc::decode_scaled(&vga, 2).unwrap();
        }));
        old.push(time(&mut || {
            let mut dec = jpeg_decoder::Decoder::new(vga.as_slice());
            dec.read_info().unwrap();
            dec.scale(320, 240).unwrap();
            let data = dec.decode().unwrap();
            pre.run_rgb(&RgbImage {
                width: 320,
                height: 240,
                data,
            })
            .unwrap();
        }));
    }
    println!(
        "{} bytes (640x480): preprocess median {:.3} ms (decode alone {:.3} ms); old path (jpeg-decoder 1/2 + same resize) {:.3} ms",
        vga.len(),
        median(&mut fast),
        median(&mut decode),
        median(&mut old)
    );
}
