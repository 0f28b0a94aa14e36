//! 8. **Scaling** (`--scaling`, issue #33): `sim-eval run nuscenes-mini-cv` from an empty
//! planner cache (training, folds and episodes) and again with the cache warm (the closed
//! loop alone), each with 1 thread and with every core, through the CLI's own functions.
//! Goal: at least [`GOAL_SPEEDUP_2_CORES`]× with 2 cores; the figure for any other core
//! count is reported as measured. The four runs' reports are byte-identical (checked).

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;

use super::{ScratchDir, TimedCommand, time_cli};

/// Goal for the speed-up of both runs with 2 cores over 1 thread.
pub const GOAL_SPEEDUP_2_CORES: f64 = 1.7;
/// The scenario timed.
pub const SCENARIO: &str = "nuscenes-mini-cv";

/// The section's figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScalingBench {
    pub scenario: String,
    pub cores: usize,
    pub cold_one: TimedCommand,
    pub cold_all: TimedCommand,
    pub warm_one: TimedCommand,
    pub warm_all: TimedCommand,
    pub cold_speedup: f64,
    pub warm_speedup: f64,
    /// [`GOAL_SPEEDUP_2_CORES`] on 2 cores; `None` elsewhere (reported, no goal).
    pub goal: Option<f64>,
}

/// Time the four runs.
pub fn scaling_bench(root: &Path) -> Result<ScalingBench> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let scratch = ScratchDir::new("scaling")?;
    let run = |threads: usize, cache: &str, reports: &str, what: &str| {
        let args: Vec<String> = vec![
            "run".into(),
            SCENARIO.into(),
            "--dataroot".into(),
            root.display().to_string(),
            "--threads".into(),
            threads.to_string(),
            "--cache-dir".into(),
            scratch.0.join(cache).display().to_string(),
            "--reports".into(),
            scratch.0.join(reports).display().to_string(),
        ];
        time_cli(
            &format!("sim-eval run {SCENARIO} --threads {threads} ({what})"),
            &args,
        )
    };
    let cold_one = run(1, "cache-1", "r1", "empty planner cache")?;
    let cold_all = run(cores, "cache-n", "rn", "empty planner cache")?;
    let warm_one = run(1, "cache-1", "w1", "warm cache: the closed loop alone")?;
    let warm_all = run(cores, "cache-n", "wn", "warm cache: the closed loop alone")?;
    let json = |d: &str| std::fs::read(scratch.0.join(d).join(format!("{SCENARIO}.json")));
    let first = json("r1")?;
    for d in ["rn", "w1", "wn"] {
        if json(d)? != first {
            bail!("bench: the {SCENARIO} report with {d} differs from the 1-thread run's");
        }
    }
    Ok(ScalingBench {
        scenario: SCENARIO.into(),
        cores,
        cold_speedup: cold_one.wall_s / cold_all.wall_s,
        warm_speedup: warm_one.wall_s / warm_all.wall_s,
        cold_one,
        cold_all,
        warm_one,
        warm_all,
        goal: (cores == 2).then_some(GOAL_SPEEDUP_2_CORES),
    })
}

/// The section as plain text.
pub fn render_scaling(s: &ScalingBench) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "\n8. scaling: {} with 1 thread and {} (every core); the reports are byte-identical",
        s.scenario, s.cores
    );
    for c in [&s.cold_one, &s.cold_all, &s.warm_one, &s.warm_all] {
        let cpu = c
            .cpu_s
            .map_or_else(String::new, |x| format!(" (cpu/wall {:.2})", x / c.wall_s));
        let _ = writeln!(o, "   {:<72} {:>8.1} s{cpu}", c.command, c.wall_s);
    }
    let verdict = |x: f64| match s.goal {
        Some(g) if x >= g => format!("goal ≥ {g}×: met"),
        Some(g) => format!("goal ≥ {g}×: NOT met"),
        None => format!("no goal for {} cores", s.cores),
    };
    let _ = writeln!(
        o,
        "   speed-up with {} cores: empty cache {:.2}× ({}); the closed loop alone {:.2}× ({})",
        s.cores,
        s.cold_speedup,
        verdict(s.cold_speedup),
        s.warm_speedup,
        verdict(s.warm_speedup)
    );
    o
}
