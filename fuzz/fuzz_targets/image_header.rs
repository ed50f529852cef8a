//! The header reader and the decode behind it (JPEG and PNG): any bytes give an answer or an
//! error, never a panic, and never a decode of a frame the header check did not see.
#![no_main]

use libfuzzer_sys::fuzz_target;
use squeezepose_model::preprocess::{decode_rgb, read_header};
use squeezepose_model::{Preprocessor, ResizePolicy};

fuzz_target!(|data: &[u8]| {
    if let Ok((_, w, h)) = read_header(data) {
        // Bounded by the fuzzer's input size only through the pixel limit: keep runs fast.
        if u64::from(w) * u64::from(h) <= 4_000_000 {
            if let Ok(img) = decode_rgb(data) {
                assert_eq!((img.width, img.height), (w, h), "decoded another frame than the header's");
            }
            let _ = Preprocessor::new(32, 24, ResizePolicy::CoverCenterCrop).run(data);
        }
    }
});
