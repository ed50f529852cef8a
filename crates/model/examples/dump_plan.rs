//! Prints the ops of tract's optimized plan for a model file (to see what tract fused):
//! `cargo run -p squeezepose-model --example dump_plan -- MODEL.onnx`.

use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "model.onnx".into());
    let bytes = std::fs::read(&path)?;
    let spec = squeezepose_model::read_model(&bytes)?.spec;
    let (w, h) = (spec.input_width, spec.input_height);
    let model = tract_onnx::onnx()
        .model_for_read(&mut bytes.as_slice())?
        .with_input_fact(0, f32::fact([1, 3, h, w]).into())?
        .into_optimized()?;
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    for node in model.nodes() {
        *counts.entry(node.op().name().to_string()).or_default() += 1;
    }
    for (op, n) in counts {
        println!("{n:4} {op}");
    }
    for node in model.nodes().iter().take(12) {
        println!("{} {} {:?}", node.name, node.op().name(), node.op().info()?);
    }
    Ok(())
}
