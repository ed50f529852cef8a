//! Runs one of the paper's protocols (`squeezepose bench accuracy` without the rest of the CLI):
//! `cargo run -p squeezepose-demo --example protocol -- puzzle|atrium [SEEDS] [DIR] [--quick]`.

use squeezepose_demo::protocol::{Protocol, ProtocolConfig, format_report, run};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let protocol = Protocol::parse(args.first().map_or("puzzle", String::as_str))
        .ok_or_else(|| anyhow::anyhow!("puzzle or atrium"))?;
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let dir = args.get(2).map_or_else(
        || format!("squeezepose-data/bench/{}", protocol.as_str()),
        Clone::clone,
    );
    let report = run(&ProtocolConfig {
        protocol,
        dir: dir.clone().into(),
        seeds: (1..=seeds).collect(),
        renders: None,
        quick: args.iter().any(|a| a == "--quick"),
        steps: None,
        fresh: false,
        progress: true,
    })?;
    print!("{}", format_report(&report));
    println!("report: {dir}/report.json");
    Ok(())
}
