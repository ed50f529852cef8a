//! Writes the demo atrium and a few views of each flight into a folder:
//! `cargo run -p squeezepose-demo --example generate_scene -- DIR [SEED]`.

use squeezepose_demo::{capture, flights, scene};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(
        args.next()
            .unwrap_or_else(|| "squeezepose-data/demo/scene".into()),
    );
    let seed = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let generated = scene::generate(&dir, seed, 1.0)?;
    let mesh = squeezepose_render::load_scene(&generated.obj, &Default::default())?;
    let f = flights::flights(seed, 0.05);
    let camera = capture::demo_camera();
    for (name, poses) in [
        ("train", &f.train),
        ("medium", &f.test_medium),
        ("low", &f.test_low),
    ] {
        capture::capture(
            &mesh,
            &camera,
            poses,
            &dir.join(name),
            seed,
            Some(&capture::camera_effects()),
            name,
        )?;
    }
    println!("{}", generated.obj.display());
    Ok(())
}
