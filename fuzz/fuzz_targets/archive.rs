//! The archive reader (tar, tar.gz, zip) with the upload limits: any archive unpacks or fails,
//! never panics, and never writes outside its destination.
#![no_main]

use libfuzzer_sys::fuzz_target;
use squeezepose_dataset::archive;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("upload");
    std::fs::write(&file, data).unwrap();
    let dest = dir.path().join("out");
    std::fs::create_dir(&dest).unwrap();
    let _ = archive::extract(&file, &dest, archive::Limits::default());
    // Nothing may appear beside the destination.
    let mut names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert_eq!(names, ["out", "upload"], "the archive wrote outside its destination");
});
