//! Hostile archives and datasets, each built here, each refused with a clear error variant (never a
//! panic, a local write error or a file read outside the dataset); and the valid inputs next to
//! them still accepted.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use squeezepose_dataset::archive::{self, ArchiveError, Limits};
use squeezepose_dataset::{DatasetError, LoadOptions, ReadLimits, cambridge, colmap, load};

// ------------------------------------------------------------------------------------------------
// Archives

/// Writes `bytes` as an upload in a fresh folder and extracts it into `out` there.
fn unpack(
    bytes: &[u8],
    limits: Limits,
) -> (tempfile::TempDir, Result<archive::Extracted, ArchiveError>) {
    let dir = tempfile::tempdir().unwrap();
    let upload = dir.path().join("upload");
    fs::write(&upload, bytes).unwrap();
    let r = archive::extract(&upload, &dir.path().join("out"), limits);
    (dir, r)
}

/// A tar entry header (GNU format) with the name written as is (no checks, no long-name entry).
fn raw_header(name: &[u8], kind: tar::EntryType, size: u64) -> tar::Header {
    let mut header = tar::Header::new_gnu();
    header.as_gnu_mut().unwrap().name[..name.len()].copy_from_slice(name);
    header.set_size(size);
    header.set_mode(0o644);
    header.set_entry_type(kind);
    header.set_cksum();
    header
}

/// A tar of `entries` (header, data), data padded to blocks, with the end-of-archive blocks.
fn raw_tar(entries: &[(tar::Header, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (header, data) in entries {
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out.resize(out.len().div_ceil(512) * 512, 0);
    }
    out.extend_from_slice(&[0u8; 1024]);
    out
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap()
}

#[test]
fn a_file_then_a_file_under_it_is_a_conflict_not_a_write_error() {
    for (what, bytes) in [
        ("tar", archive::tar_of(&[("x", b"1"), ("x/y", b"2")])),
        ("zip", archive::zip_of(&[("x", b"1"), ("x/y", b"2")])),
        (
            "tar, folder then file",
            archive::tar_of(&[("x/y", b"2"), ("x", b"1")]),
        ),
        (
            "tar, twice",
            archive::tar_of(&[("d/a", b"1"), ("d/a", b"2")]),
        ),
        (
            "deep",
            archive::tar_of(&[("a/b", b"1"), ("a/b/c/d/e", b"2")]),
        ),
    ] {
        let (_dir, r) = unpack(&bytes, Limits::default());
        match r {
            Err(ArchiveError::Conflict { name, reason }) => {
                assert!(!reason.is_empty(), "{what}: {name}");
            }
            other => panic!("{what}: expected Conflict, got {other:?}"),
        }
    }
    let (_, r) = unpack(
        &archive::tar_of(&[("x", b"1"), ("x/y", b"2")]),
        Limits::default(),
    );
    let msg = r.unwrap_err().to_string();
    assert!(msg.contains("x/y") && msg.contains("not a folder"), "{msg}");
}

#[test]
fn names_over_the_length_and_depth_limits_are_refused() {
    let long = "n".repeat(300);
    let too_long_path = vec!["d".repeat(40); 30].join("/");
    let too_deep = format!("{}f", "d/".repeat(40));
    for name in [&long, &too_long_path, &too_deep] {
        for (what, bytes) in [
            ("tar", archive::tar_of(&[(name.as_str(), b"x")])),
            ("zip", archive::zip_of(&[(name.as_str(), b"x")])),
        ] {
            let (dir, r) = unpack(&bytes, Limits::default());
            match r {
                Err(ArchiveError::BadName {
                    name: shown,
                    reason,
                }) => {
                    assert!(shown.chars().count() <= 101, "{what}: name shortened");
                    assert!(reason.contains("more than"), "{what}: {reason}");
                }
                other => panic!("{what} {}: expected BadName, got {other:?}", name.len()),
            }
            assert!(
                fs::read_dir(dir.path().join("out"))
                    .unwrap()
                    .next()
                    .is_none()
            );
        }
    }
    // A newline in a name would split a line of the pose files that name it.
    let (_, r) = unpack(&archive::zip_of(&[("a\nb.png", b"x")]), Limits::default());
    assert!(matches!(r, Err(ArchiveError::BadName { .. })), "{r:?}");
    // At the limits: accepted.
    let ok = "n".repeat(255);
    let deep = format!("{}f", "d/".repeat(31));
    let (dir, r) = unpack(
        &archive::tar_of(&[(ok.as_str(), b"x"), (deep.as_str(), b"y")]),
        Limits::default(),
    );
    assert_eq!(r.unwrap().files.len(), 2);
    assert_eq!(fs::read(dir.path().join("out").join(&ok)).unwrap(), b"x");
}

#[test]
fn escaping_paths_links_and_devices_are_refused() {
    // Absolute and `..` paths, in zip (tar's are tested in the unit tests).
    for name in ["/etc/x", "../x", "a/../../x"] {
        let (_, r) = unpack(&archive::zip_of(&[(name, b"x")]), Limits::default());
        assert!(
            matches!(r, Err(ArchiveError::UnsafePath(_))),
            "{name}: {r:?}"
        );
    }
    // Symbolic and hard links.
    for kind in [tar::EntryType::Symlink, tar::EntryType::Link] {
        let mut header = raw_header(b"passwd", kind, 0);
        header.set_link_name("/etc/passwd").unwrap();
        header.set_cksum();
        let (dir, r) = unpack(&raw_tar(&[(header, Vec::new())]), Limits::default());
        assert!(matches!(r, Err(ArchiveError::Link(_))), "{kind:?}: {r:?}");
        assert!(fs::symlink_metadata(dir.path().join("out/passwd")).is_err());
    }
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    w.add_symlink(
        "passwd",
        "/etc/passwd",
        zip::write::SimpleFileOptions::default(),
    )
    .unwrap();
    let (_, r) = unpack(&w.finish().unwrap().into_inner(), Limits::default());
    assert!(matches!(r, Err(ArchiveError::Link(_))), "{r:?}");
    // Devices and fifos.
    for kind in [
        tar::EntryType::Char,
        tar::EntryType::Block,
        tar::EntryType::Fifo,
    ] {
        let (dir, r) = unpack(
            &raw_tar(&[(raw_header(b"dev", kind, 0), Vec::new())]),
            Limits::default(),
        );
        assert!(
            matches!(r, Err(ArchiveError::Unsupported { .. })),
            "{kind:?}: {r:?}"
        );
        assert!(fs::symlink_metadata(dir.path().join("out/dev")).is_err());
    }
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let device = zip::write::SimpleFileOptions::default().external_attributes(0o020_644 << 16);
    w.start_file("dev", device).unwrap();
    let (_, r) = unpack(&w.finish().unwrap().into_inner(), Limits::default());
    assert!(matches!(r, Err(ArchiveError::Unsupported { .. })), "{r:?}");
}

#[test]
fn entry_counts_and_sizes_are_bounded_on_what_is_read() {
    let names: Vec<String> = (0..20).map(|i| format!("f{i}")).collect();
    let files: Vec<(&str, &[u8])> = names.iter().map(|n| (n.as_str(), &b"x"[..])).collect();
    let few = Limits {
        max_entries: 10,
        ..Limits::default()
    };
    for bytes in [archive::tar_of(&files), archive::zip_of(&files)] {
        let (_, r) = unpack(&bytes, few);
        assert!(matches!(r, Err(ArchiveError::TooLarge(_))), "{r:?}");
    }
    // One file over the per-file limit; many files over the total. Zip bombs (deflated zeros)
    // and a gzip-compressed tar bomb alike.
    let zeros = vec![0u8; 200_000];
    let one = Limits {
        max_entry_bytes: 100_000,
        ..Limits::default()
    };
    let all = Limits {
        max_bytes: 300_000,
        ..Limits::default()
    };
    let big = [("big.bin", &zeros[..])];
    let two = [("a", &zeros[..]), ("b", &zeros[..])];
    for (limits, files) in [(one, &big[..]), (all, &two[..])] {
        for bytes in [
            archive::tar_of(files),
            gzip(&archive::tar_of(files)),
            archive::zip_of(files),
        ] {
            let (_, r) = unpack(&bytes, limits);
            assert!(matches!(r, Err(ArchiveError::TooLarge(_))), "{r:?}");
        }
    }
    // The same within the limits.
    let (_, r) = unpack(&gzip(&archive::tar_of(&two)), Limits::default());
    assert_eq!(r.unwrap().bytes, 400_000);
}

/// Offsets of the uncompressed-size fields of a zip's local and central headers.
fn patch_zip_sizes(zip: &mut [u8], size: u32) {
    let local = zip.windows(4).position(|w| w == b"PK\x03\x04").unwrap();
    zip[local + 22..local + 26].copy_from_slice(&size.to_le_bytes());
    let central = zip.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
    zip[central + 24..central + 28].copy_from_slice(&size.to_le_bytes());
}

#[test]
fn a_zip_entry_that_inflates_past_its_declared_size_is_stopped() {
    let zeros = vec![0u8; 1_000_000];
    let mut bytes = archive::zip_of(&[("bomb.bin", &zeros[..])]);
    assert!(bytes.len() < 20_000, "deflated zeros are small");
    // It declares 10 bytes: under every limit, but the data inflates to a megabyte.
    patch_zip_sizes(&mut bytes, 10);
    let limits = Limits {
        max_entry_bytes: 1000,
        ..Limits::default()
    };
    let (dir, r) = unpack(&bytes, limits);
    assert!(
        matches!(r, Err(ArchiveError::TooLarge(_) | ArchiveError::Corrupt(_))),
        "{r:?}"
    );
    // Nothing over the limit is left on disk.
    let written = fs::metadata(dir.path().join("out/bomb.bin")).map_or(0, |m| m.len());
    assert!(written <= 1000, "{written} bytes written");
}

#[test]
fn a_tar_long_name_that_declares_a_gigabyte_is_stopped_at_the_header_limit() {
    // A GNU long-name header declaring 1 GiB, followed by 2 MiB of name: the tar crate would read
    // the whole declared name into memory.
    let long_name = raw_header(b"././@LongLink", tar::EntryType::GNULongName, 1 << 30);
    let mut bytes = long_name.as_bytes().to_vec();
    bytes.extend(std::iter::repeat_n(b'a', 2 << 20));
    for bytes in [bytes.clone(), gzip(&bytes)] {
        let (_, r) = unpack(&bytes, Limits::default());
        match r {
            Err(ArchiveError::TooLarge(what)) => assert!(what.contains("headers"), "{what}"),
            other => panic!("expected TooLarge, got {other:?}"),
        }
    }
    // A pax header likewise.
    let pax = raw_header(b"././@PaxHeader", tar::EntryType::XHeader, 1 << 30);
    let mut bytes = pax.as_bytes().to_vec();
    bytes.extend(std::iter::repeat_n(b'1', 2 << 20));
    let (_, r) = unpack(&bytes, Limits::default());
    assert!(matches!(r, Err(ArchiveError::TooLarge(_))), "{r:?}");
}

#[test]
fn valid_archives_still_unpack_with_folders_long_names_and_a_pax_global_header() {
    let long = format!("dataset/{}/frame.png", "s".repeat(150));
    let mut builder = tar::Builder::new(Vec::new());
    // A pax global header, as `git archive` writes first.
    let record = b"52 comment=0123456789012345678901234567890123456789\n";
    builder
        .append(
            &raw_header(
                b"pax_global_header",
                tar::EntryType::XGlobalHeader,
                record.len() as u64,
            ),
            &record[..],
        )
        .unwrap();
    let mut dir_header = tar::Header::new_gnu();
    dir_header.set_entry_type(tar::EntryType::Directory);
    dir_header.set_mode(0o755);
    dir_header.set_size(0);
    builder
        .append_data(&mut dir_header, "dataset/", std::io::empty())
        .unwrap();
    for (name, data) in [
        (long.as_str(), &b"png"[..]),
        ("dataset/images.txt", b"# empty\n"),
    ] {
        let mut header = tar::Header::new_gnu();
        header.set_size(data.len() as u64);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        builder.append_data(&mut header, name, data).unwrap();
    }
    let bytes = builder.into_inner().unwrap();
    for bytes in [bytes.clone(), gzip(&bytes)] {
        let (dir, r) = unpack(&bytes, Limits::default());
        let x = r.unwrap();
        assert_eq!(x.files.len(), 2);
        assert_eq!(
            fs::read(dir.path().join("out").join(&long)).unwrap(),
            b"png"
        );
        assert!(!dir.path().join("out/pax_global_header").exists());
    }
}

// ------------------------------------------------------------------------------------------------
// Datasets

const CAMERAS: &str = "1 PINHOLE 640 480 500 500 320 240\n";
/// A Cambridge pose: centre (0, 0, 0), identity rotation.
const POSE: &str = "0 0 0 1 0 0 0";

fn touch(path: &Path) {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    fs::write(path, b"image").unwrap();
}

fn bad_rows(err: DatasetError) -> Vec<(usize, String)> {
    match err {
        DatasetError::BadRows(rows) => rows.into_iter().map(|r| (r.line, r.message)).collect(),
        other => panic!("expected bad rows, got {other}"),
    }
}

/// A file outside the dataset that a name may try to reach.
fn secret() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("secret.png");
    fs::write(&path, b"root:x:0:0:root:/root:/bin/bash\n").unwrap();
    (dir, path)
}

#[test]
fn image_names_that_leave_the_dataset_are_bad_rows_in_every_format() {
    let (_outside, secret) = secret();
    let escaping = [
        "/etc/passwd".to_string(),
        "../../etc/passwd".to_string(),
        secret.display().to_string(),
        "images/../../secret.png".to_string(),
    ];
    let opts = |require_images| LoadOptions {
        require_images,
        ..LoadOptions::default()
    };
    for name in &escaping {
        for require_images in [true, false] {
            // COLMAP.
            let dir = tempfile::tempdir().unwrap();
            fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
            fs::write(
                dir.path().join("images.txt"),
                format!("1 1 0 0 0 0 0 0 1 ok.png\n\n2 1 0 0 0 0 0 0 1 {name}\n\n"),
            )
            .unwrap();
            touch(&dir.path().join("ok.png"));
            let rows = bad_rows(load(dir.path(), &opts(require_images)).unwrap_err());
            assert_eq!(rows.len(), 1, "{name}: {rows:?}");
            assert_eq!(rows[0].0, 3);
            assert!(
                rows[0].1.contains("not a relative path inside the dataset"),
                "{rows:?}"
            );
            // With --skip-bad the row is dropped, the good one kept, nothing resolved outside.
            let d = load(
                dir.path(),
                &LoadOptions {
                    skip_bad: true,
                    ..opts(require_images)
                },
            )
            .unwrap();
            assert_eq!(d.images.len(), 1);
            assert_eq!(d.images[0].name, "ok.png");

            // Cambridge.
            let file = dir.path().join("dataset_train.txt");
            fs::write(
                &file,
                format!("{}ok.png {POSE}\n{name} {POSE}\n", cambridge::HEADER),
            )
            .unwrap();
            let rows = bad_rows(cambridge::read(&file, &opts(require_images)).unwrap_err());
            assert_eq!(rows.len(), 1, "{name}: {rows:?}");
            assert!(
                rows[0].1.contains("not a relative path inside the dataset"),
                "{rows:?}"
            );
        }
    }
}

#[cfg(unix)]
#[test]
fn symbolic_links_to_outside_files_are_not_followed_in_any_format() {
    use std::os::unix::fs::symlink;
    let (_outside, secret) = secret();
    let no_leak = |e: &str| assert!(!e.contains("root:x"), "the secret leaked: {e}");

    // COLMAP: an image that is a link, an image under a linked folder, a linked images.txt.
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    fs::write(
        dir.path().join("images.txt"),
        "1 1 0 0 0 0 0 0 1 link.png\n\n2 1 0 0 0 0 0 0 1 sub/secret.png\n\n",
    )
    .unwrap();
    fs::create_dir_all(dir.path().join("images")).unwrap();
    symlink(&secret, dir.path().join("images/link.png")).unwrap();
    symlink(secret.parent().unwrap(), dir.path().join("sub")).unwrap();
    let rows = bad_rows(load(dir.path(), &LoadOptions::default()).unwrap_err());
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(
        rows.iter().all(|r| r.1.contains("symbolic link")),
        "{rows:?}"
    );
    let linked = tempfile::tempdir().unwrap();
    fs::write(linked.path().join("cameras.txt"), CAMERAS).unwrap();
    symlink(&secret, linked.path().join("images.txt")).unwrap();
    let err = load(linked.path(), &LoadOptions::default()).unwrap_err();
    assert!(matches!(err, DatasetError::Invalid { .. }), "{err}");
    assert!(err.to_string().contains("symbolic link"), "{err}");
    no_leak(&err.to_string());

    // Cambridge: a row naming a link.
    let cam = tempfile::tempdir().unwrap();
    symlink(&secret, cam.path().join("a.png")).unwrap();
    let file = cam.path().join("dataset_train.txt");
    fs::write(&file, format!("{}a.png 0 0 0 1 0 0 0\n", cambridge::HEADER)).unwrap();
    let rows = bad_rows(load(&file, &LoadOptions::default()).unwrap_err());
    assert!(rows[0].1.contains("symbolic link"), "{rows:?}");

    // 7-Scenes: a colour image that is a link, and a pose file that is a link (its content must
    // not end up in the error).
    let seq = tempfile::tempdir().unwrap();
    fs::write(
        seq.path().join("frame-000000.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    symlink(&secret, seq.path().join("frame-000000.color.png")).unwrap();
    symlink(&secret, seq.path().join("frame-000001.pose.txt")).unwrap();
    touch(&seq.path().join("frame-000001.color.png"));
    let err = load(seq.path(), &LoadOptions::default()).unwrap_err();
    no_leak(&err.to_string());
    let rows = bad_rows(err);
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(
        rows.iter().all(|r| r.1.contains("symbolic link")),
        "{rows:?}"
    );
    // A sequence folder that is a link is not a sequence.
    let scene = tempfile::tempdir().unwrap();
    symlink(seq.path(), scene.path().join("seq-01")).unwrap();
    assert!(load(scene.path(), &LoadOptions::default()).is_err());
}

#[test]
fn colmap_images_resolve_in_the_sparse_layout_but_not_beside_the_dataset() {
    let project = tempfile::tempdir().unwrap();
    let model = project.path().join("sparse/0");
    fs::create_dir_all(&model).unwrap();
    fs::write(model.join("cameras.txt"), CAMERAS).unwrap();
    fs::write(model.join("images.txt"), "1 1 0 0 0 0 0 0 1 a.png\n\n").unwrap();
    touch(&project.path().join("images/a.png"));
    let d = load(project.path(), &LoadOptions::default()).unwrap();
    assert_eq!(
        d.images[0].path.as_deref(),
        Some(project.path().join("images/a.png").as_path())
    );
    // A model folder not in a `sparse` folder does not look in its parent's images/.
    let other = project.path().join("model");
    fs::create_dir_all(&other).unwrap();
    fs::copy(model.join("cameras.txt"), other.join("cameras.txt")).unwrap();
    fs::copy(model.join("images.txt"), other.join("images.txt")).unwrap();
    let rows = bad_rows(load(&other, &LoadOptions::default()).unwrap_err());
    assert!(rows[0].1.contains("not found"), "{rows:?}");
}

fn small_limits() -> ReadLimits {
    ReadLimits {
        max_line_bytes: 256,
        max_points_line_bytes: 4096,
        max_images: 5,
        max_bad_rows: 3,
        max_pose_file_bytes: 512,
        ..ReadLimits::default()
    }
}

fn colmap_dir(images: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    fs::write(dir.path().join("images.txt"), images).unwrap();
    dir
}

fn with_limits(limits: ReadLimits) -> LoadOptions {
    LoadOptions {
        require_images: false,
        limits,
        ..LoadOptions::default()
    }
}

#[test]
fn colmap_points_lines_are_skipped_up_to_their_limit_and_other_long_lines_refused() {
    let points = |n: usize| {
        (0..n)
            .map(|i| format!("{}.5 {}.25 -1", i, i + 1))
            .collect::<Vec<_>>()
            .join(" ")
    };
    // A points line longer than a row, within its own limit: skipped, not kept.
    let ok = colmap_dir(&format!(
        "1 1 0 0 0 0 0 0 1 a.png\n{}\n2 1 0 0 0 0 0 0 1 b.png\n\n",
        points(100)
    ));
    assert!(points(100).len() > 256);
    let d = load(ok.path(), &with_limits(small_limits())).unwrap();
    assert_eq!(d.images.len(), 2);
    // Over its limit (a "gigabyte" line, scaled down): refused at the limit.
    let big = colmap_dir(&format!("1 1 0 0 0 0 0 0 1 a.png\n{}\n", points(1000)));
    match load(big.path(), &with_limits(small_limits())) {
        Err(DatasetError::TooLarge { message, .. }) => {
            assert!(message.starts_with("line 2:"), "{message}")
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    // A long line that is not a points line, or not after an image row.
    for images in [
        format!("1 1 0 0 0 0 0 0 1 {}.png\n\n", "a".repeat(300)),
        format!("1 1 0 0 0 0 0 0 1 a.png\n{}\n", "x ".repeat(200)),
        format!("# {}\n", "c".repeat(300)),
    ] {
        let dir = colmap_dir(&images);
        let r = load(dir.path(), &with_limits(small_limits()));
        assert!(matches!(r, Err(DatasetError::TooLarge { .. })), "{r:?}");
    }
}

#[test]
fn row_counts_and_bad_rows_are_bounded() {
    let rows: String = (1..=8)
        .map(|i| format!("{i} 1 0 0 0 0 0 0 1 f{i}.png\n\n"))
        .collect();
    let dir = colmap_dir(&rows);
    let r = load(dir.path(), &with_limits(small_limits()));
    match r {
        Err(DatasetError::TooLarge { message, .. }) => {
            assert!(message.contains("more than 5 images"), "{message}")
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    // Bad rows: the read stops after the limit instead of listing them all.
    let bad: String = (1..=5).map(|i| format!("{i} nan\n\n")).collect();
    let dir = colmap_dir(&bad);
    let r = load(dir.path(), &with_limits(small_limits()));
    match r {
        Err(DatasetError::TooLarge { message, .. }) => {
            assert!(message.contains("more than 3 bad rows"), "{message}")
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    // Cambridge the same.
    let file = dir.path().join("dataset_train.txt");
    let rows: String = (1..=8)
        .map(|i| format!("f{i}.png 0 0 0 1 0 0 0\n"))
        .collect();
    fs::write(&file, format!("{}{rows}", cambridge::HEADER)).unwrap();
    let r = cambridge::read(&file, &with_limits(small_limits()));
    assert!(matches!(r, Err(DatasetError::TooLarge { .. })), "{r:?}");
}

#[test]
fn absurd_cameras_are_bad_rows() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cameras.txt");
    let many = vec!["1.0"; 1000].join(" ");
    fs::write(
        &file,
        format!(
            "1 PINHOLE 100000 100000 500 500 320 240\n\
             2 PINHOLE 640 480 {many}\n\
             3 PINHOLE 640 480 -500 500 320 240\n\
             4 PINHOLE 640 480 500 nan 320 240\n\
             5 PINHOLE 0 480 500 500 320 240\n\
             6 PINHOLE 640 480 0 500 320 240\n\
             7 PINHOLE 640 480 500 inf 320 240\n\
             8 PINHOLE 8192 8192 500 500 320 240\n"
        ),
    )
    .unwrap();
    let rows = bad_rows(colmap::read_cameras(&file).unwrap_err());
    let lines: Vec<usize> = rows.iter().map(|r| r.0).collect();
    assert_eq!(lines, [1, 2, 3, 4, 5, 6, 7], "{rows:?}");
    assert!(rows[0].1.contains("pixels"), "{rows:?}");
    assert!(rows[1].1.contains("1000 parameters"), "{rows:?}");
    // Too many cameras.
    let cams: String = (1..=8)
        .map(|i| format!("{i} PINHOLE 640 480 500 500 320 240\n"))
        .collect();
    fs::write(&file, cams).unwrap();
    let r = colmap::read_cameras_within(
        &file,
        &ReadLimits {
            max_cameras: 5,
            ..ReadLimits::default()
        },
    );
    assert!(matches!(r, Err(DatasetError::TooLarge { .. })), "{r:?}");
    assert_eq!(colmap::read_cameras(&file).unwrap().len(), 8);
}

#[test]
fn long_and_odd_image_names_are_bad_rows() {
    let long = "n".repeat(600);
    let deep = format!("{}f.png", "d/".repeat(40));
    let dir = colmap_dir(&format!(
        "1 1 0 0 0 0 0 0 1 {long}\n\n2 1 0 0 0 0 0 0 1 {deep}\n\n3 1 0 0 0 0 0 0 1 a\u{1}b.png\n\n"
    ));
    let rows = bad_rows(load(dir.path(), &with_limits(ReadLimits::default())).unwrap_err());
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert!(rows[0].1.contains("600 bytes"), "{rows:?}");
    assert!(rows[1].1.contains("levels deep"), "{rows:?}");
    assert!(rows[2].1.contains("control characters"), "{rows:?}");
}

#[test]
fn a_seven_scenes_pose_file_over_its_limit_is_a_bad_row() {
    let seq = tempfile::tempdir().unwrap();
    let matrix = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
    fs::write(seq.path().join("frame-000000.pose.txt"), matrix).unwrap();
    fs::write(
        seq.path().join("frame-000001.pose.txt"),
        format!("{matrix}{}", "\n".repeat(1000)),
    )
    .unwrap();
    let rows = bad_rows(load(seq.path(), &with_limits(small_limits())).unwrap_err());
    assert_eq!(rows.len(), 1, "{rows:?}");
    assert!(rows[0].1.contains("larger than the 512 bytes"), "{rows:?}");
    let d = load(seq.path(), &with_limits(ReadLimits::default())).unwrap();
    assert_eq!(d.images.len(), 2);
}
