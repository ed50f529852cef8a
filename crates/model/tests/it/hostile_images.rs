//! Images built to make the header check and the decoder disagree (a small frame for the check, a
//! huge one for the decoder), images too small to localize, and PNG headers out of place: each is
//! a clear error from the header alone, never an allocation of the hidden frame.

use squeezepose_model::preprocess::{
    ImageError, MAX_PIXELS, MIN_SIDE, check_min_size, decode_rgb, read_header,
};
use squeezepose_model::{Preprocessor, ResizePolicy, RgbImage};

fn gradient(w: u32, h: u32) -> RgbImage {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&[(x * 255 / w) as u8, (y * 255 / h) as u8, 128]);
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn jpeg(img: &RgbImage) -> Vec<u8> {
    let mut buf = Vec::new();
    jpeg_encoder::Encoder::new(&mut buf, 90)
        .encode(
            &img.data,
            img.width as u16,
            img.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
    buf
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().unwrap();
        writer.write_image_data(&gradient(w, h).data).unwrap();
    }
    buf
}

/// Offset of the first frame header (SOF0) of an encoder's well-formed JPEG.
fn sof_offset(jpeg: &[u8]) -> usize {
    let mut i = 2;
    loop {
        assert_eq!(jpeg[i], 0xFF, "well-formed marker structure");
        if jpeg[i + 1] == 0xC0 {
            return i;
        }
        i += 2 + u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
    }
}

/// The marker walk the header check did before: `FF 00` taken for a segment with a length.
fn naive_jpeg_size(bytes: &[u8]) -> Option<(u32, u32)> {
    let mut i = 2;
    loop {
        while bytes.get(i) == Some(&0xFF) && bytes.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        let marker = *bytes.get(i + 1)?;
        let len = u16::from_be_bytes([*bytes.get(i + 2)?, *bytes.get(i + 3)?]) as usize;
        match marker {
            0xC0..=0xCF if !matches!(marker, 0xC4 | 0xC8 | 0xCC) => {
                let h = u16::from_be_bytes([bytes[i + 5], bytes[i + 6]]) as u32;
                let w = u16::from_be_bytes([bytes[i + 7], bytes[i + 8]]) as u32;
                return Some((w, h));
            }
            0xD9 | 0xDA => return None,
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => i += 2 + len,
        }
    }
}

/// `real` (an encoder's JPEG) with its frame header set to `w`×`h`, behind a decoy: after SOI,
/// `FF 00 00 06` — a 6-byte segment to a walk that takes `FF 00` for a marker, stuffing followed
/// by stray bytes to `jpeg-decoder` — then an APP15 segment whose payload is a 1×1 frame header.
/// The naive walk lands inside the APP15 and finds 1×1; the decoder skips the APP15 whole and
/// finds the real frame.
fn decoy(real: &[u8], w: u16, h: u16) -> Vec<u8> {
    let fake_sof = [
        0xFF, 0xC0, 0x00, 0x11, 0x08, 0x00, 0x01, 0x00, 0x01, 0x03, 1, 0x11, 0, 2, 0x11, 0, 3,
        0x11, 0,
    ];
    let mut out = vec![0xFF, 0xD8, 0xFF, 0x00, 0x00, 0x06, 0xFF, 0xEF];
    out.extend_from_slice(&((fake_sof.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&fake_sof);
    let mut rest = real[2..].to_vec();
    let sof = sof_offset(real) - 2;
    rest[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    rest[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    out.extend_from_slice(&rest);
    out
}

#[test]
fn a_frame_hidden_behind_an_ff00_decoy_is_the_one_checked_and_refused() {
    let real = jpeg(&gradient(64, 48));
    let bomb = decoy(&real, 20_000, 20_000);
    // The decoy works on the old walk, and jpeg-decoder sees the hidden frame.
    assert_eq!(naive_jpeg_size(&bomb), Some((1, 1)));
    let mut dec = jpeg_decoder::Decoder::new(&bomb[..]);
    dec.read_info().unwrap();
    let info = dec.info().unwrap();
    assert_eq!((info.width, info.height), (20_000, 20_000));
    // Our header reader finds the same frame, so every path refuses it from the header.
    let too_large = |r: Result<_, ImageError>| {
        matches!(
            r,
            Err(ImageError::TooLarge {
                width: 20_000,
                height: 20_000
            })
        )
    };
    assert!(too_large(read_header(&bomb).map(|_| ())));
    assert!(too_large(decode_rgb(&bomb).map(|_| ())));
    let pre = Preprocessor::new(224, 224, ResizePolicy::CoverCenterCrop);
    assert!(too_large(pre.run(&bomb).map(|_| ())));
    // The fast decoder is strict about markers and refuses the decoy on its own.
    assert!(squeezepose_model::jpeg_dc::decode(&bomb).is_err());
}

#[test]
fn stray_bytes_stuffing_and_fill_between_segments_are_walked_as_the_decoder_walks_them() {
    let img = gradient(64, 48);
    let real = jpeg(&img);
    // The decoy in front of a frame within the limits: the frame found is the real one, 64x48,
    // and the image decodes exactly as the clean file does.
    let tricked = decoy(&real, 64, 48);
    assert_eq!(naive_jpeg_size(&tricked), Some((1, 1)));
    assert_eq!(read_header(&tricked).unwrap().1, 64);
    assert_eq!(read_header(&tricked).unwrap().2, 48);
    assert_eq!(decode_rgb(&tricked).unwrap(), decode_rgb(&real).unwrap());
    // (Under 2x the target, so both go through jpeg-decoder: the fast decoder refuses the decoy.)
    let pre = Preprocessor::new(40, 30, ResizePolicy::CoverCenterCrop);
    assert_eq!(pre.jpeg_reduction(64, 48), 1);
    assert_eq!(pre.run(&tricked).unwrap(), pre.run(&real).unwrap());
    // Fill bytes before a marker and stray bytes between segments (libjpeg and jpeg-decoder skip
    // both) before the frame header.
    let sof = sof_offset(&real);
    let mut padded = real[..sof].to_vec();
    padded.extend_from_slice(&[0x12, 0x34, 0xFF, 0x00, 0x56, 0xFF, 0xFF, 0xFF]);
    padded.extend_from_slice(&real[sof..]);
    assert_eq!(read_header(&padded).unwrap().1, 64);
    assert_eq!(decode_rgb(&padded).unwrap(), decode_rgb(&real).unwrap());
}

#[test]
fn markers_the_decoder_refuses_before_the_frame_are_refused_by_the_header_check() {
    let real = jpeg(&gradient(64, 48));
    let sof = sof_offset(&real);
    // RST0, TEM, a second SOI, a reserved marker, a scan: none may come before the frame header.
    for marker in [0xD0u8, 0x01, 0xD8, 0x02, 0xDA, 0xDC] {
        let mut bytes = real[..sof].to_vec();
        bytes.extend_from_slice(&[0xFF, marker, 0x00, 0x04, 0x00, 0x00]);
        bytes.extend_from_slice(&real[sof..]);
        assert!(
            matches!(read_header(&bytes), Err(ImageError::Decode { .. })),
            "marker {marker:#04X}"
        );
        let mut dec = jpeg_decoder::Decoder::new(&bytes[..]);
        assert!(
            dec.read_info().is_err(),
            "jpeg-decoder on marker {marker:#04X}"
        );
    }
    // A restart interval segment of the wrong length, as the decoder refuses it.
    let mut bytes = real[..sof].to_vec();
    bytes.extend_from_slice(&[0xFF, 0xDD, 0x00, 0x05, 0x00, 0x00, 0x00]);
    bytes.extend_from_slice(&real[sof..]);
    assert!(read_header(&bytes).is_err());
}

#[test]
fn images_too_small_to_localize_are_refused_with_their_size() {
    let pre = Preprocessor::new(64, 48, ResizePolicy::CoverCenterCrop);
    assert_eq!(MIN_SIDE, 16);
    for (w, h) in [(1, 1), (15, 200), (200, 15)] {
        let bytes = png(w, h);
        // The header itself is fine (storing a small image is not an error)…
        assert_eq!(read_header(&bytes).unwrap().1, w);
        // …but it cannot be localized.
        match pre.run(&bytes) {
            Err(ImageError::TooSmall { width, height }) => assert_eq!((width, height), (w, h)),
            other => panic!("{w}x{h}: expected TooSmall, got {other:?}"),
        }
        assert!(matches!(
            check_min_size(w, h),
            Err(ImageError::TooSmall { .. })
        ));
    }
    let one = jpeg(&gradient(1, 1));
    let err = pre.run(&one).unwrap_err();
    assert!(matches!(
        err,
        ImageError::TooSmall {
            width: 1,
            height: 1
        }
    ));
    assert!(err.to_string().contains("1x1"), "{err}");
    // The smallest accepted size works.
    assert!(pre.run(&png(16, 16)).is_ok());
    assert!(pre.run(&jpeg(&gradient(16, 16))).is_ok());
    assert!(check_min_size(16, 16).is_ok());
}

#[test]
fn the_pixel_limit_keeps_one_decode_near_one_gigabyte() {
    // The worst cases measured (progressive CMYK through jpeg-decoder, see MAX_PIXELS): 9.5 bytes
    // per pixel through the preprocessing, 18.1 for a full decode.
    const {
        assert!(MAX_PIXELS as f64 * 9.5 < 0.7e9);
        assert!(MAX_PIXELS as f64 * 18.1 < 1.25e9);
    }
    // A 64-megapixel phone's full-size photo is accepted, 100 megapixels are not.
    let header_only = |w: u16, h: u16| {
        let mut b = vec![0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x11, 0x08];
        b.extend_from_slice(&h.to_be_bytes());
        b.extend_from_slice(&w.to_be_bytes());
        b.extend_from_slice(&[3, 1, 0x11, 0, 2, 0x11, 0, 3, 0x11, 0]);
        b
    };
    assert_eq!(read_header(&header_only(9248, 6936)).unwrap().1, 9248);
    assert!(matches!(
        read_header(&header_only(10_000, 10_000)),
        Err(ImageError::TooLarge { .. })
    ));
}

/// A PNG chunk with its CRC.
fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    let mut crc = 0xFFFF_FFFFu32;
    for &b in &body {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    out.extend_from_slice(&body);
    out.extend_from_slice(&(!crc).to_be_bytes());
    out
}

#[test]
fn a_png_whose_first_chunk_is_not_ihdr_is_refused() {
    let good = png(32, 32);
    // A text chunk before the IHDR: where the header check reads the size there is none, and the
    // decoder refuses a chunk before IHDR.
    let mut bytes = good[..8].to_vec();
    bytes.extend_from_slice(&chunk(b"tEXt", b"Comment\0hello"));
    bytes.extend_from_slice(&good[8..]);
    assert!(matches!(
        read_header(&bytes),
        Err(ImageError::Decode { format: "PNG", .. })
    ));
    let pre = Preprocessor::new(32, 32, ResizePolicy::Stretch);
    assert!(pre.run(&bytes).is_err());
    // A second IHDR announcing a bomb after the first: the decoder refuses it.
    let mut bytes = good[..33].to_vec();
    let mut ihdr = 30_000u32.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&30_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    bytes.extend_from_slice(&chunk(b"IHDR", &ihdr));
    bytes.extend_from_slice(&good[33..]);
    assert!(matches!(
        pre.run(&bytes),
        Err(ImageError::Decode { format: "PNG", .. })
    ));
}
