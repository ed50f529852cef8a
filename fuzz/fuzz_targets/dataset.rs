//! The dataset readers (COLMAP text, Cambridge `dataset_*.txt`, 7-Scenes pose files): the first
//! byte picks the layout, the rest is the file(s); any input reads or fails, never panics.
#![no_main]

use libfuzzer_sys::fuzz_target;
use squeezepose_dataset::{LoadOptions, cambridge, colmap, seven_scenes};

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let opts = LoadOptions {
        require_images: false,
        ..Default::default()
    };
    match which % 3 {
        0 => {
            // cameras.txt and images.txt, split at the first NUL.
            let split = rest.iter().position(|&b| b == 0).unwrap_or(rest.len());
            let (cameras, images) = rest.split_at(split);
            std::fs::write(root.join("cameras.txt"), cameras).unwrap();
            std::fs::write(root.join("images.txt"), images.get(1..).unwrap_or(&[])).unwrap();
            let _ = colmap::read(root, &opts);
        }
        1 => {
            let file = root.join("dataset_train.txt");
            std::fs::write(&file, rest).unwrap();
            let _ = cambridge::read(&file, &opts);
        }
        _ => {
            let seq = root.join("seq-01");
            std::fs::create_dir(&seq).unwrap();
            std::fs::write(seq.join("frame-000000.pose.txt"), rest).unwrap();
            std::fs::write(seq.join("frame-000000.color.png"), b"").unwrap();
            let _ = seven_scenes::read(root, &opts);
        }
    }
});
