//! No input of at most 1 MB makes the server use more than 1 GB of memory or more than 5 s of
//! CPU. The real `squeezepose serve` over SQLite takes a catalogue of hostile (and of
//! legitimate but expensive) inputs, each at most 1 MB, on the routes that take uploads; before
//! each request the server's peak resident set is reset (`/proc/PID/clear_refs`), after it the
//! peak (`VmHWM`) and the CPU time it spent (all its threads, and the scene check's child
//! process) are read. Every answer must be a JSON 2xx or 4xx, and the server alive at the end.
//! The table printed is what the note reports.

use std::io::{Read, Write};
use std::time::Duration;

use bytes::Bytes;
use squeezepose_model::{ModelMeta, ModelSpec, Weights, write_onnx};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::EnvironmentFields;

use crate::common;
use common::grid_obj;
use common::server::{Server, http_get};

const MB: usize = 1_000_000;
const GB: u64 = 1_000_000_000;

/// One request of the catalogue.
struct Case {
    name: &'static str,
    method: &'static str,
    path: &'static str,
    content_type: String,
    body: Vec<u8>,
}

fn case(
    name: &'static str,
    method: &'static str,
    path: &'static str,
    ct: &str,
    body: Vec<u8>,
) -> Case {
    Case {
        name,
        method,
        path,
        content_type: ct.to_owned(),
        body,
    }
}

/// A flat-coloured JPEG of `w` × `h` (quality 1: a few bits per block).
fn flat_jpeg(w: u16, h: u16, color: jpeg_encoder::ColorType, progressive: bool) -> Vec<u8> {
    let channels = match color {
        jpeg_encoder::ColorType::Cmyk => 4,
        _ => 3,
    };
    let pixels = vec![128u8; usize::from(w) * usize::from(h) * channels];
    let mut out = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut out, 1);
    encoder.set_progressive(progressive);
    encoder.encode(&pixels, w, h, color).unwrap();
    out
}

/// The largest flat JPEG (square, at most 8192 a side, the pixel limit) that fits in 1 MB.
fn largest_flat_jpeg(color: jpeg_encoder::ColorType, progressive: bool) -> Vec<u8> {
    let mut side = 8192;
    loop {
        let jpeg = flat_jpeg(side, side, color, progressive);
        if jpeg.len() <= MB {
            return jpeg;
        }
        side -= 256;
    }
}

/// A flat-coloured 16-bit RGBA PNG of `side` × `side`, compressed as far as it goes.
fn flat_png16(side: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, side, side);
        encoder.set_color(png::ColorType::Rgba);
        encoder.set_depth(png::BitDepth::Sixteen);
        encoder.set_compression(png::Compression::High);
        let mut writer = encoder.write_header().unwrap();
        let mut stream = writer.stream_writer().unwrap();
        let row = vec![0x80u8; side as usize * 8];
        for _ in 0..side {
            stream.write_all(&row).unwrap();
        }
        stream.finish().unwrap();
    }
    out
}

/// `jpeg` with its frame header's size changed to `w` × `h` (the data stays that of the small
/// frame).
fn jpeg_declaring(mut jpeg: Vec<u8>, w: u16, h: u16) -> Vec<u8> {
    let sof = jpeg
        .windows(2)
        .position(|m| m[0] == 0xFF && (m[1] == 0xC0 || m[1] == 0xC2))
        .expect("a frame header");
    jpeg[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    jpeg[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    jpeg
}

/// A tar.gz whose one entry declares `declared` bytes and holds `real` zero bytes (gzip turns a
/// gigabyte of zeros into about a megabyte).
fn tar_gz_bomb(declared: u64, real: u64) -> Vec<u8> {
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let mut header = tar::Header::new_gnu();
    header.set_path("sparse/images.txt").unwrap();
    header.set_size(declared);
    header.set_mode(0o644);
    header.set_entry_type(tar::EntryType::Regular);
    header.set_cksum();
    gz.write_all(header.as_bytes()).unwrap();
    let zeros = vec![0u8; 1 << 20];
    let mut left = real;
    while left > 0 {
        let n = left.min(zeros.len() as u64) as usize;
        gz.write_all(&zeros[..n]).unwrap();
        left -= n as u64;
    }
    gz.finish().unwrap()
}

/// A zip whose one entry deflates `bytes` zero bytes.
fn zip_bomb(bytes: u64) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .compression_level(Some(9))
        .large_file(bytes > u64::from(u32::MAX));
    w.start_file("images/frame-000.jpg", options).unwrap();
    let zeros = vec![0u8; 1 << 20];
    let mut left = bytes;
    while left > 0 {
        let n = left.min(zeros.len() as u64) as usize;
        w.write_all(&zeros[..n]).unwrap();
        left -= n as u64;
    }
    w.finish().unwrap().into_inner()
}

fn zip_of(files: &[(&str, &[u8])]) -> Vec<u8> {
    squeezepose_dataset::archive::zip_of(files)
}

/// A zipped OBJ grid of `n` × `n` quads.
fn grid_zip(n: usize) -> Vec<u8> {
    zip_of(&[("grid.obj", grid_obj(n).as_bytes())])
}

/// The largest zipped OBJ grid that fits in 1 MB.
fn largest_grid_zip() -> Vec<u8> {
    let mut n = 600;
    loop {
        let zip = grid_zip(n);
        if zip.len() <= MB {
            return zip;
        }
        n -= 20;
    }
}

/// A GLB of `json` and a binary chunk.
fn glb(json: &str, bin: &[u8]) -> Vec<u8> {
    let mut json = json.as_bytes().to_vec();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut bin = bin.to_vec();
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    out
}

/// The catalogue: every body at most 1 MB.
fn catalogue() -> Vec<Case> {
    use jpeg_encoder::ColorType::{Cmyk, Rgb};
    const LOCALIZE: &str = "/v1/environments/yard/localize";
    const DATASETS: &str = "/v1/environments/yard/datasets?format=colmap";
    const SCENE: &str = "/v1/environments/yard/scene";
    let small = flat_jpeg(64, 48, Rgb, false);
    let mut cases = vec![
        // The largest images the server decodes (2^26 pixels), as small as they get.
        case(
            "jpeg ~8000² baseline",
            "POST",
            LOCALIZE,
            "image/jpeg",
            largest_flat_jpeg(Rgb, false),
        ),
        case(
            "jpeg ~8000² progressive",
            "POST",
            LOCALIZE,
            "image/jpeg",
            largest_flat_jpeg(Rgb, true),
        ),
        case(
            "jpeg ~8000² progressive CMYK",
            "POST",
            LOCALIZE,
            "image/jpeg",
            largest_flat_jpeg(Cmyk, true),
        ),
        case(
            "png 8192² RGBA 16-bit",
            "POST",
            LOCALIZE,
            "image/png",
            flat_png16(8192),
        ),
        // Headers that lie about the frame.
        case(
            "jpeg declaring 65535²",
            "POST",
            LOCALIZE,
            "image/jpeg",
            jpeg_declaring(small.clone(), 65535, 65535),
        ),
        case(
            "jpeg declaring 8192² over 64×48 data",
            "POST",
            LOCALIZE,
            "image/jpeg",
            jpeg_declaring(small.clone(), 8192, 8192),
        ),
    ];
    // The most images one request may carry, and one more.
    for (name, n) in [("multipart 32 images", 32), ("multipart 33 images", 33)] {
        let parts: Vec<(&str, Option<&str>, &[u8])> = (0..n)
            .map(|_| ("image", Some("f.jpg"), small.as_slice()))
            .collect();
        let body = squeezepose_infer_api::multipart::build("b0undary", &parts);
        cases.push(case(
            name,
            "POST",
            LOCALIZE,
            "multipart/form-data; boundary=b0undary",
            body,
        ));
    }
    cases.extend([
        // Decompression bombs: a gigabyte of zeros in a megabyte.
        case("tar.gz declaring 1 GB", "POST", DATASETS, "application/gzip", tar_gz_bomb(1 << 30, 800 << 20)),
        case("tar.gz declaring 60 MB, 800 MB inside", "POST", DATASETS, "application/gzip", tar_gz_bomb(60 << 20, 800 << 20)),
        case("zip of 800 MB of zeros", "POST", DATASETS, "application/zip", zip_bomb(800 << 20)),
        // A megabyte of rows naming images that are not there.
        case("colmap: 12 000 rows, no images", "POST", DATASETS, "application/x-tar", {
            let mut images = String::from("# images\n");
            let mut i = 0;
            while images.len() < 900_000 {
                i += 1;
                images.push_str(&format!("{i} 1 0 0 0 0 0 0 1 frame-{i:06}.jpg\n\n"));
            }
            let cameras = b"1 PINHOLE 640 480 500 500 320 240\n";
            squeezepose_dataset::archive::tar_of(&[
                ("sparse/images.txt", images.as_bytes()),
                ("sparse/cameras.txt", cameras),
            ])
        }),
        // Meshes (a zip or a GLB, loaded in the scene check's child process).
        case("zip: OBJ of a megabyte of faces naming vertex 10⁹", "PUT", SCENE, "application/zip", {
            let mut obj = String::from("v 0 0 0\nv 1 0 0\nv 0 1 0\n");
            while obj.len() < 990_000 {
                obj.push_str("f 1 2 1000000000\n");
            }
            zip_of(&[("m.obj", obj.as_bytes())])
        }),
        case("zip: the largest OBJ grid in a megabyte", "PUT", SCENE, "application/zip", largest_grid_zip()),
        case("zip: PLY declaring 4·10⁹ vertices", "PUT", SCENE, "application/zip", zip_of(&[(
            "m.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        )])),
        case("glb: an accessor of 4·10⁹ vertices", "PUT", SCENE, "model/gltf-binary", glb(
            r#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":12}],"bufferViews":[{"buffer":0,"byteLength":12}],"accessors":[{"bufferView":0,"componentType":5126,"count":4000000000,"type":"VEC3"}],"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}],"nodes":[{"mesh":0}],"scenes":[{"nodes":[0]}]}"#,
            &[0; 12],
        )),
        case("glb: nodes nested 20 000 deep", "PUT", SCENE, "model/gltf-binary", {
            let nodes: Vec<String> = (0..20_000)
                .map(|i| if i + 1 < 20_000 { format!(r#"{{"children":[{}]}}"#, i + 1) } else { "{}".into() })
                .collect();
            glb(&format!(r#"{{"asset":{{"version":"2.0"}},"nodes":[{}],"scenes":[{{"nodes":[0]}}]}}"#, nodes.join(",")), &[])
        }),
        // A job payload nested a million deep.
        case("json nested 500 000 deep", "POST", "/v1/environments/yard/jobs", "application/json", {
            let mut body = "[".repeat(500_000);
            body.push_str(&"]".repeat(500_000));
            body.into_bytes()
        }),
    ]);
    for c in &cases {
        assert!(c.body.len() <= MB, "{}: {} bytes", c.name, c.body.len());
    }
    cases
}

/// Sends one request over a fresh connection: the status and the body.
fn send(base: &str, key: &str, c: &Case) -> (u16, String) {
    let host = base.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(host).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(120)))
        .unwrap();
    write!(
        stream,
        "{} {} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {key}\r\nContent-Type: {}\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        c.method,
        c.path,
        c.content_type,
        c.body.len()
    )
    .unwrap();
    // The server may answer (and close) before it has read everything.
    let _ = stream.write_all(&c.body);
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer);
    let answer = String::from_utf8_lossy(&answer).into_owned();
    let status = answer
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{}: no HTTP answer: {answer:?}", c.name));
    let body = answer
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    (status, body)
}

/// The process's CPU time so far (its threads, and its children it has waited for), seconds.
fn cpu_seconds(pid: u32, ticks: f64) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // pid (comm) state ppid … : fields after the command's closing parenthesis, from 3 on.
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .unwrap()
        .1
        .split_whitespace()
        .collect();
    let field = |n: usize| fields[n - 3].parse::<f64>().unwrap();
    (field(14) + field(15) + field(16) + field(17)) / ticks
}

/// A size line of `/proc/PID/status` (`VmHWM`: the peak resident set since the last reset,
/// `VmRSS`: the resident set now), bytes.
fn status_bytes(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with(field)).unwrap();
    let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kb * 1024
}

#[test]
fn no_input_of_a_megabyte_costs_the_server_a_gigabyte_or_five_seconds() {
    let root = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}/db.sqlite", root.path().display());
    let storage = format!("file://{}/blobs", root.path().display());
    // An environment with an active model at the default input size, set up before the server
    // starts (it loads active models at start).
    tokio::runtime::Runtime::new().unwrap().block_on(async {
        let store = Store::connect(&url).await.unwrap();
        let blobs = BlobStore::open(&storage).unwrap();
        let env = store
            .environments()
            .create("yard", EnvironmentFields::default())
            .await
            .unwrap();
        let spec = ModelSpec::squeezenet11(224, 224);
        let onnx = write_onnx(&spec, &Weights::kaiming(&spec, 1), &ModelMeta::default()).unwrap();
        let blob = blobs.put_bytes(Bytes::from(onnx)).await.unwrap();
        let model = store
            .models()
            .create_for_job(env.id, &blob.key, &serde_json::json!({}), None)
            .await
            .unwrap();
        store
            .models()
            .activate(env.id, model.version)
            .await
            .unwrap();
    });
    let server = Server::start(&url, &storage);
    let pid = server.child.id();
    let ticks: f64 = String::from_utf8(
        std::process::Command::new("getconf")
            .arg("CLK_TCK")
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap()
    .trim()
    .parse()
    .unwrap();
    // Ready: the model is loaded.
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !http_get_status(&server.http, "/readyz") {
        assert!(
            std::time::Instant::now() < deadline,
            "the server never got ready"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let rss_before = status_bytes(pid, "VmRSS:");
    let mut failures = Vec::new();
    println!(
        "{:<52} {:>6} {:>9} {:>10}",
        "input (≤ 1 MB)", "status", "CPU s", "peak MB"
    );
    for c in catalogue() {
        std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
        let before = cpu_seconds(pid, ticks);
        let (status, body) = send(&server.http, &server.admin_key, &c);
        let cpu = cpu_seconds(pid, ticks) - before;
        let peak = status_bytes(pid, "VmHWM:");
        println!(
            "{:<52} {status:>6} {cpu:>9.2} {:>10.0}",
            c.name,
            peak as f64 / 1e6
        );
        let json: Option<serde_json::Value> = serde_json::from_str(&body).ok();
        if !(200..500).contains(&status) || json.is_none() {
            failures.push(format!("{}: {status} {body}", c.name));
        }
        if peak > GB {
            failures.push(format!("{}: peak {peak} bytes", c.name));
        }
        if cpu > 5.0 {
            failures.push(format!("{}: {cpu:.2} s of CPU", c.name));
        }
    }
    assert!(http_get(&server.http, "/healthz").contains("ok"));
    // The memory is back to normal: what the catalogue took was given back (to within what the
    // allocator keeps for reuse).
    std::thread::sleep(Duration::from_millis(500));
    let rss_after = status_bytes(pid, "VmRSS:");
    println!(
        "resident set: {:.0} MB before the catalogue, {:.0} MB after",
        rss_before as f64 / 1e6,
        rss_after as f64 / 1e6
    );
    if rss_after > rss_before + 256 * MB as u64 {
        failures.push(format!(
            "the resident set grew from {rss_before} to {rss_after} bytes"
        ));
    }
    server.stop();
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Whether `GET path` answers 200.
fn http_get_status(base: &str, path: &str) -> bool {
    let host = base.trim_start_matches("http://");
    let Ok(mut stream) = std::net::TcpStream::connect(host) else {
        return false;
    };
    let _ = write!(stream, "GET {path} HTTP/1.0\r\nHost: {host}\r\n\r\n");
    let mut answer = String::new();
    let _ = stream.read_to_string(&mut answer);
    answer.starts_with("HTTP/1.0 200") || answer.starts_with("HTTP/1.1 200")
}
