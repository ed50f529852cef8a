//! The demo: the paper's two protocols ([`crate::protocol`]) on generated environments, one seed
//! each, with the defaults every entry point trains with; the report shows both Table-3 lines.

use std::path::PathBuf;

use serde::Serialize;

use crate::protocol::{self, Protocol, ProtocolConfig, ProtocolReport};

/// How to run the demo.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    /// Where everything is written (`./squeezepose-data/demo` by default).
    pub dir: PathBuf,
    /// The smaller run (a quarter of the training steps, a third of the renders, half the Atrium's
    /// flights).
    pub quick: bool,
    /// Optimizer steps of every model in place of the recipe's budget (a smoke run).
    pub steps: Option<usize>,
    /// Regenerate everything instead of reusing what exists.
    pub fresh: bool,
    /// Seed of the environments, the flights, rendering and training.
    pub seed: u64,
}

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct DemoReport {
    /// The Puzzle protocol's report.
    pub puzzle: ProtocolReport,
    /// The Atrium protocol's report.
    pub atrium: ProtocolReport,
    /// The text report file.
    pub report_txt: PathBuf,
    /// The Atrium's models, the augmented one last (the one the demo serves).
    pub models: Vec<PathBuf>,
    /// The Atrium's low-coverage test flight (its images are what the demo localizes).
    pub low_flight: PathBuf,
}

/// Runs both protocols and writes `report.txt` and `report.json` into the folder.
pub fn run(config: &DemoConfig) -> anyhow::Result<DemoReport> {
    if config.fresh && config.dir.exists() {
        std::fs::remove_dir_all(&config.dir)?;
    }
    let one = |protocol: Protocol| ProtocolConfig {
        protocol,
        dir: config.dir.join(protocol.as_str()),
        seeds: vec![config.seed],
        renders: None,
        quick: config.quick,
        steps: config.steps,
        fresh: false,
        progress: true,
    };
    let puzzle = protocol::run(&one(Protocol::Puzzle))?;
    let atrium = protocol::run(&one(Protocol::Atrium))?;
    let models = atrium
        .runs
        .first()
        .map(|r| r.models.clone())
        .unwrap_or_default();
    let report_txt = config.dir.join("report.txt");
    let report = DemoReport {
        low_flight: config
            .dir
            .join("atrium")
            .join(format!("seed-{}", config.seed))
            .join("flights")
            .join("test_low"),
        puzzle,
        atrium,
        report_txt: report_txt.clone(),
        models,
    };
    std::fs::write(&report_txt, format_report(&report))?;
    std::fs::write(
        config.dir.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}

/// Both protocols' Table-3 lines.
pub fn format_report(r: &DemoReport) -> String {
    let mut s = String::from(
        "squeezepose demo: the paper's two protocols on generated environments (SqueezePoseNet \
         without and with views rendered from the mesh)\n\n",
    );
    s.push_str(&protocol::format_report(&r.puzzle));
    s.push('\n');
    s.push_str(&protocol::format_report(&r.atrium));
    s.push_str("\ntime per stage:");
    for (name, report) in [("puzzle", &r.puzzle), ("atrium", &r.atrium)] {
        for run in &report.runs {
            for (step, secs) in &run.seconds {
                s.push_str(&format!(" {name} {step} {secs:.0} s;"));
            }
        }
    }
    s.push('\n');
    s
}
