//! The glTF loader, confined as for an upload, as GLB (binary) and as glTF (JSON): any file loads
//! or fails, never panics, and never reads outside its folder.
#![no_main]

use libfuzzer_sys::fuzz_target;
use squeezepose_render::{LoadOptions, LoadPolicy, load_scene_with};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let name = if data.starts_with(b"glTF") { "scene.glb" } else { "scene.gltf" };
    let path = dir.path().join(name);
    std::fs::write(&path, data).unwrap();
    let _ = load_scene_with(&path, &LoadOptions::default(), &LoadPolicy::confined(dir.path()));
});
