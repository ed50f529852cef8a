//! Preprocessing: exact-size images untouched, DCT-domain JPEG reduction, crop geometry, colour
//! types, and bad input (empty, non-image, truncated, corrupt, decompression bombs).

use crate::common;

use squeezepose_model::preprocess::{ImageError, ImageFormat, MAX_PIXELS, decode_rgb, read_header};
use squeezepose_model::{IMAGENET_MEAN, IMAGENET_STD, Preprocessor, ResizePolicy, RgbImage};

fn png(w: u32, h: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) -> Vec<u8> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut writer = enc.write_header().unwrap();
        writer.write_image_data(data).unwrap();
    }
    buf
}

fn jpeg(img: &RgbImage, quality: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    let enc = jpeg_encoder::Encoder::new(&mut buf, quality);
    enc.encode(
        &img.data,
        img.width as u16,
        img.height as u16,
        jpeg_encoder::ColorType::Rgb,
    )
    .unwrap();
    buf
}

fn noise_image(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = common::Rng::new(seed);
    RgbImage {
        width: w,
        height: h,
        data: (0..w * h * 3).map(|_| rng.next_u64() as u8).collect(),
    }
}

/// A smooth image (gradients), on which a reduced decode and a full decode agree closely.
fn smooth_image(w: u32, h: u32) -> RgbImage {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let fx = x as f32 / w as f32;
            let fy = y as f32 / h as f32;
            data.push((255.0 * fx) as u8);
            data.push((255.0 * fy) as u8);
            data.push((127.0 + 100.0 * (6.0 * fx + 3.0 * fy).sin()) as u8);
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn normalized(v: u8, c: usize) -> f32 {
    (v as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
}

#[test]
fn an_image_of_exactly_the_input_size_is_only_normalized() {
    let img = noise_image(64, 48, 1);
    let bytes = png(64, 48, png::ColorType::Rgb, png::BitDepth::Eight, &img.data);
    for policy in [ResizePolicy::CoverCenterCrop, ResizePolicy::Stretch] {
        let pre = Preprocessor::new(64, 48, policy);
        let mut out = vec![0.0; pre.tensor_len()];
        let info = pre.run_into(&bytes, &mut out).unwrap();
        assert!(!info.resampled);
        assert_eq!(info.format, ImageFormat::Png);
        let plane = 64 * 48;
        for i in 0..plane {
            for c in 0..3 {
                assert_eq!(
                    out[c * plane + i],
                    normalized(img.data[3 * i + c], c),
                    "pixel {i} channel {c}"
                );
            }
        }
    }
    // The same for a JPEG: its decoded pixels, not resampled.
    let bytes = jpeg(&img, 90);
    let decoded = decode_rgb(&bytes).unwrap();
    let out = Preprocessor::new(64, 48, ResizePolicy::CoverCenterCrop)
        .run(&bytes)
        .unwrap();
    assert_eq!(out[0], normalized(decoded.data[0], 0));
    assert_eq!(
        out[2 * 64 * 48 + 100],
        normalized(decoded.data[3 * 100 + 2], 2)
    );
}

#[test]
fn large_jpegs_are_reduced_in_the_dct_domain_and_agree_with_a_full_decode() {
    let img = smooth_image(1800, 1000);
    let bytes = jpeg(&img, 92);
    let pre = Preprocessor::new(224, 224, ResizePolicy::CoverCenterCrop);
    // Cover crop: 1000x1000 source pixels for 224 -> 4.46 per pixel -> 1/4.
    assert_eq!(pre.jpeg_reduction(1800, 1000), 4);
    assert_eq!(pre.jpeg_reduction(4000, 2250), 8);
    assert_eq!(pre.jpeg_reduction(447, 447), 1, "below 2x: full decode");
    assert_eq!(pre.jpeg_reduction(448, 448), 2);
    let mut out = vec![0.0; pre.tensor_len()];
    let info = pre.run_into(&bytes, &mut out).unwrap();
    assert_eq!(info.original, (1800, 1000));
    assert_eq!(info.decoded, (450, 250));
    assert!(info.resampled);
    // Reference: the full-resolution decode, resized by the same policy.
    let full = pre.run_rgb(&decode_rgb(&bytes).unwrap()).unwrap();
    let mean_abs: f32 = out
        .iter()
        .zip(&full)
        .map(|(a, b)| (a - b).abs())
        .sum::<f32>()
        / out.len() as f32;
    assert!(
        mean_abs < 0.03,
        "mean |reduced - full| = {mean_abs} (normalized units)"
    );
    // And against the analytic image at the centre pixel (x = 900, y = 500 of the original).
    let c = 112 * 224 + 112;
    let expect_r = normalized((255.0 * 0.5f32) as u8, 0);
    assert!((out[c] - expect_r).abs() < 0.05, "{} vs {expect_r}", out[c]);
}

#[test]
fn cover_crops_the_centre_and_stretch_keeps_everything() {
    // Four vertical stripes, 112 px each: green, red, blue, green.
    let (w, h) = (448u32, 224u32);
    let mut data = Vec::new();
    for _ in 0..h {
        for x in 0..w {
            data.extend_from_slice(match x / 112 {
                0 | 3 => &[0, 255, 0],
                1 => &[255, 0, 0],
                _ => &[0, 0, 255],
            });
        }
    }
    let bytes = png(w, h, png::ColorType::Rgb, png::BitDepth::Eight, &data);
    let plane = 112 * 112;
    let px = |t: &[f32], x: usize, y: usize| {
        [
            t[y * 112 + x],
            t[plane + y * 112 + x],
            t[2 * plane + y * 112 + x],
        ]
    };
    let red = [normalized(255, 0), normalized(0, 1), normalized(0, 2)];
    let blue = [normalized(0, 0), normalized(0, 1), normalized(255, 2)];
    let green = [normalized(0, 0), normalized(255, 1), normalized(0, 2)];
    let cover = Preprocessor::new(112, 112, ResizePolicy::CoverCenterCrop)
        .run(&bytes)
        .unwrap();
    assert_eq!(px(&cover, 2, 50), red);
    assert_eq!(px(&cover, 109, 50), blue);
    let stretch = Preprocessor::new(112, 112, ResizePolicy::Stretch)
        .run(&bytes)
        .unwrap();
    assert_eq!(px(&stretch, 2, 50), green);
    assert_eq!(px(&stretch, 40, 50), red);
    assert_eq!(px(&stretch, 70, 50), blue);
    assert_eq!(px(&stretch, 109, 50), green);
}

#[test]
fn grayscale_alpha_and_16_bit_pngs_become_rgb() {
    // 16x16: the smallest image the preprocessing accepts (MIN_SIDE).
    let pre = Preprocessor::new(16, 16, ResizePolicy::Stretch);
    let plane = 16 * 16;
    let gray = png(
        16,
        16,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &[100; 16 * 16],
    );
    let out = pre.run(&gray).unwrap();
    assert_eq!(out[0], normalized(100, 0));
    assert_eq!(out[plane], normalized(100, 1));
    let rgba: Vec<u8> = (0..plane).flat_map(|_| [10, 20, 30, 0]).collect();
    let out = pre
        .run(&png(
            16,
            16,
            png::ColorType::Rgba,
            png::BitDepth::Eight,
            &rgba,
        ))
        .unwrap();
    assert_eq!(
        [out[0], out[plane], out[2 * plane]],
        [normalized(10, 0), normalized(20, 1), normalized(30, 2)]
    );
    let rgb16: Vec<u8> = (0..plane).flat_map(|_| [200, 7, 50, 7, 0, 7]).collect();
    let out = pre
        .run(&png(
            16,
            16,
            png::ColorType::Rgb,
            png::BitDepth::Sixteen,
            &rgb16,
        ))
        .unwrap();
    assert_eq!(
        [out[0], out[plane], out[2 * plane]],
        [normalized(200, 0), normalized(50, 1), normalized(0, 2)]
    );
}

/// A JPEG made of just the markers up to a frame header announcing `w`x`h`.
fn jpeg_header_only(w: u16, h: u16) -> Vec<u8> {
    let mut b = vec![
        0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10, b'J', b'F', b'I', b'F', 0, 1, 1, 0, 0, 1, 0, 1, 0, 0,
    ];
    b.extend_from_slice(&[0xFF, 0xC0, 0x00, 0x11, 0x08]);
    b.extend_from_slice(&h.to_be_bytes());
    b.extend_from_slice(&w.to_be_bytes());
    b.extend_from_slice(&[3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1]);
    b
}

#[test]
fn bad_images_are_clear_errors() {
    let pre = Preprocessor::new(64, 64, ResizePolicy::CoverCenterCrop);
    let good_jpeg = jpeg(&smooth_image(320, 240), 90);
    let good_png = png(
        32,
        32,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &[7; 32 * 32 * 3],
    );
    assert!(matches!(pre.run(&[]), Err(ImageError::Empty)));
    assert!(matches!(
        pre.run(b"GIF89a this is not supported"),
        Err(ImageError::UnsupportedFormat)
    ));
    assert!(matches!(
        pre.run(b"{\"json\": true}"),
        Err(ImageError::UnsupportedFormat)
    ));
    // Truncations at many points: always an error, never a panic or a silently grey image.
    for cut in [
        3,
        10,
        100,
        good_jpeg.len() / 3,
        good_jpeg.len() / 2,
        good_jpeg.len() - 10,
    ] {
        let r = pre.run(&good_jpeg[..cut]);
        assert!(
            r.is_err(),
            "JPEG cut at {cut} of {} decoded",
            good_jpeg.len()
        );
    }
    for cut in [8, 20, 40, good_png.len() / 2, good_png.len() - 5] {
        assert!(pre.run(&good_png[..cut]).is_err(), "PNG cut at {cut}");
    }
    // Corrupt: markers destroyed after the header; PNG CRC broken.
    let mut corrupt = good_jpeg.clone();
    let sos = corrupt.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    for b in &mut corrupt[sos - 200..sos] {
        *b = 0xFF;
    }
    assert!(pre.run(&corrupt).is_err());
    let mut corrupt = good_png.clone();
    corrupt[40] ^= 0xFF;
    assert!(matches!(pre.run(&corrupt), Err(ImageError::Decode { .. })));
    // Decompression bombs: refused from the header, before any pixel is decoded.
    let bomb = jpeg_header_only(60_000, 60_000);
    match pre.run(&bomb) {
        Err(ImageError::TooLarge {
            width: 60_000,
            height: 60_000,
        }) => {}
        other => panic!("expected TooLarge, got {other:?}"),
    }
    let mut png_bomb = good_png.clone();
    png_bomb[16..20].copy_from_slice(&20_000u32.to_be_bytes());
    png_bomb[20..24].copy_from_slice(&10_000u32.to_be_bytes());
    assert!(matches!(
        pre.run(&png_bomb),
        Err(ImageError::TooLarge { .. })
    ));
    assert!(matches!(
        read_header(&jpeg_header_only(8192, 8193)),
        Err(ImageError::TooLarge { .. })
    ));
    assert_eq!(MAX_PIXELS, 8192 * 8192);
    assert!(read_header(&jpeg_header_only(8192, 8192)).is_ok());
    assert!(matches!(
        pre.run(&jpeg_header_only(0, 100)),
        Err(ImageError::ZeroSize)
    ));
    // Every error message says what is wrong.
    let msg = pre.run(&bomb).unwrap_err().to_string();
    assert!(msg.contains("megapixels"), "{msg}");
}
