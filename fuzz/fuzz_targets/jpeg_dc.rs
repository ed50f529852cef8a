//! The fast reduced-scale JPEG decoder: any bytes decode or fail, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((_, w, h)) = squeezepose_model::preprocess::read_header(data) {
        if u64::from(w) * u64::from(h) > 16_000_000 {
            return;
        }
    }
    let _ = squeezepose_model::jpeg_dc::decode_scaled(data, 8);
    let _ = squeezepose_model::jpeg_dc::decode_scaled(data, 2);
});
