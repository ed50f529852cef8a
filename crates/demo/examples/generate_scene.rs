//! Writes the demo atrium into a folder: `cargo run -p squeezepose-demo --example generate_scene -- DIR [SEED]`.

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .unwrap_or_else(|| "squeezepose-data/demo/scene".into());
    let seed = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let scene = squeezepose_demo::scene::generate(std::path::Path::new(&dir), seed, 1.0)?;
    println!("{}", scene.obj.display());
    Ok(())
}
