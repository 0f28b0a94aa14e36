//! `sim-eval calibrate`: the A/A test of the verdicts. Every learned row of a scenario is
//! trained and driven under disjoint training-seed sets (the scenario's seeds shifted by
//! their span: 0–4, 5–9, 10–14, …) and compared with itself, set against set, on every
//! compared metric. The true difference of each such comparison is 0, so every "holds" is a
//! false finding: the share of them is the verdicts' false-positive rate, which must stay at
//! or below 5%.
//!
//! Beside the project's method ([`pair_test`] with the scenario's clusters: folds in
//! cross-validation), the same comparisons are judged by two alternatives, so the choice of
//! method rests on this test (docs/metrics.md): the same t-interval with scenes as the
//! clusters, and the scene bootstrap of seed-averaged episodes with the 4-of-5 sign rule
//! that the project used before.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::RunContext;
use super::run::{run_scenario, scene_clusters};
use super::scenario::LoadedScenario;
use super::verdicts::PAIRED_RUN_METRICS;
use crate::metrics::{EpisodeMetrics, Metric};
use crate::output::report::RowKind;
use crate::util::stats::{
    MIN_SCENES_FOR_VERDICT, Verdict, cluster_bootstrap_mean_ci, mean, pair_test,
};

/// The scenarios `calibrate` runs by default: the cross-validated ones behind the README
/// headline.
pub const DEFAULT_SCENARIOS: [&str; 3] = [
    "nuscenes-mini-cv",
    "nuscenes-mini-cv-inputs",
    "nuscenes-mini-cv-dagger-perturbed",
];

/// Format tag of `reports/calibration.json`.
pub const CALIBRATION_FORMAT: &str = "sim-eval-calibration-v1";
/// The goal: false "holds" at most this share of the null comparisons…
pub const GOAL_FALSE_HOLDS: f64 = 0.05;
/// …over at least this many of them.
pub const GOAL_COMPARISONS: usize = 300;

/// The methods judged, the project's first.
pub const METHODS: [&str; 3] = [
    "two-way t, clusters = folds in CV (the project's)",
    "two-way t, clusters = scenes",
    "scene bootstrap of seed means + 4-of-5 sign rule (before)",
];

/// Share of a method's null comparisons that hold and whose interval excludes 0.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Rates {
    pub comparisons: usize,
    pub false_holds: usize,
    pub excludes_zero: usize,
    pub false_holds_rate: f64,
    pub excludes_zero_rate: f64,
}

impl Rates {
    fn add(&mut self, holds: bool, excludes: bool) {
        self.comparisons += 1;
        self.false_holds += holds as usize;
        self.excludes_zero += excludes as usize;
        let n = self.comparisons as f64;
        self.false_holds_rate = self.false_holds as f64 / n;
        self.excludes_zero_rate = self.excludes_zero as f64 / n;
    }
}

/// One null comparison: a row against itself under seed sets `sets`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NullCase {
    pub scenario: String,
    pub row: String,
    pub metric: Metric,
    pub sets: [usize; 2],
    pub mean_diff: f64,
    /// The project's interval and verdict.
    pub ci95: [f64; 2],
    pub p_value: f64,
    pub verdict: Verdict,
    /// The previous method's interval and verdict.
    pub bootstrap_ci95: [f64; 2],
    pub bootstrap_verdict: Verdict,
}

/// One scenario's rates, overall and per metric, for every method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioRates {
    pub scenario: String,
    pub rows: Vec<String>,
    pub scenes: usize,
    pub clusters: usize,
    #[serde(flatten)]
    pub rates: Rates,
    pub per_metric: BTreeMap<Metric, Rates>,
    /// The same per method, in [`METHODS`] order.
    pub methods: Vec<Rates>,
}

/// `reports/calibration.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub format: String,
    pub method: String,
    pub seed_sets: usize,
    /// The project's method over every scenario.
    pub comparisons: usize,
    pub false_holds_rate: f64,
    pub excludes_zero_rate: f64,
    pub goal: String,
    pub goal_met: bool,
    pub per_metric: BTreeMap<Metric, Rates>,
    /// Every method over every scenario, in [`METHODS`] order.
    pub methods: Vec<(String, Rates)>,
    pub scenarios: Vec<ScenarioRates>,
    pub cases: Vec<NullCase>,
}

/// The seeds of set `j`: the scenario's seeds shifted by `j` times their span.
pub fn seed_set(seeds: &[u64], j: usize) -> Result<Vec<u64>> {
    let (lo, hi) = (
        *seeds.iter().min().context("no seeds")?,
        *seeds.iter().max().context("no seeds")?,
    );
    let span = hi - lo + 1;
    seeds
        .iter()
        .map(|s| {
            (j as u64)
                .checked_mul(span)
                .and_then(|d| s.checked_add(d))
                .with_context(|| format!("seed set {j} of {seeds:?} overflows u64"))
        })
        .collect()
}

/// One seed set's run of a scenario: per learned row, its per-seed episode metrics.
struct SetRun {
    rows: Vec<(String, Vec<Vec<EpisodeMetrics>>)>,
    scenes: Vec<String>,
}

fn run_set(ctx: &RunContext, sc: &LoadedScenario, seeds: Vec<u64>) -> Result<SetRun> {
    let mut sc = sc.clone();
    sc.scenario.planner.seeds = Some(seeds);
    sc.scenario.planner.replicate_seeds = None;
    let out = run_scenario(ctx, &sc)?;
    let rows = out
        .report
        .planners
        .iter()
        .zip(out.metrics)
        .filter(|(p, _)| p.kind == RowKind::Learned)
        .map(|(p, m)| (p.name.clone(), m))
        .collect();
    Ok(SetRun {
        rows,
        scenes: out.episode_scenes,
    })
}

/// The previous verdict: scene bootstrap of the seed-averaged episode differences, 2000
/// resamples, with the 4-of-5 sign rule.
fn bootstrap_verdict(
    a: &[Vec<Option<f64>>],
    b: &[Vec<Option<f64>>],
    scenes: &[String],
) -> ([f64; 2], Verdict) {
    let keep: Vec<usize> = (0..scenes.len())
        .filter(|&e| a.iter().chain(b).all(|s| s[e].is_some()))
        .collect();
    let seed_mean = |s: &[Vec<Option<f64>>], e: usize| {
        mean(&s.iter().map(|x| x[e].expect("kept")).collect::<Vec<_>>())
    };
    let diffs: Vec<f64> = keep
        .iter()
        .map(|&e| seed_mean(a, e) - seed_mean(b, e))
        .collect();
    let clusters: Vec<&str> = keep.iter().map(|&e| scenes[e].as_str()).collect();
    let (_, lo, hi) = cluster_bootstrap_mean_ci(&diffs, &clusters, 2000, 0xc105ed, 0.95);
    let per_seed: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            mean(
                &keep
                    .iter()
                    .map(|&e| x[e].expect("kept") - y[e].expect("kept"))
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    ([lo, hi], Verdict::judge([lo, hi], &per_seed))
}

fn excludes(ci: [f64; 2]) -> bool {
    ci[0] > 0.0 || ci[1] < 0.0
}

/// Run the A/A test on `scenarios` with `sets` disjoint seed sets.
pub fn run_calibration(
    ctx: &RunContext,
    scenarios: &[LoadedScenario],
    sets: usize,
) -> Result<CalibrationReport> {
    if sets < 2 {
        bail!("--seed-sets must be at least 2 (each configuration is compared across sets)");
    }
    let mut cases = Vec::new();
    let mut per_scenario = Vec::new();
    let mut all = Rates::default();
    let mut all_metric: BTreeMap<Metric, Rates> = BTreeMap::new();
    let mut all_methods = vec![Rates::default(); METHODS.len()];
    let started = std::time::Instant::now();
    for (si, sc) in scenarios.iter().enumerate() {
        let p = &sc.scenario.planner;
        let base = p.train.as_ref().with_context(|| {
            format!(
                "{}: calibrate needs learned rows (an inline `train` spec)",
                sc.path.display()
            )
        })?;
        let seeds = p.seeds.clone().unwrap_or_else(|| vec![base.seed]);
        let mut runs = Vec::new();
        for j in 0..sets {
            let set = seed_set(&seeds, j)?;
            runs.push(run_set(ctx, sc, set.clone())?);
            crate::util::progress::line(&format!(
                "calibrate: {} seed set {}/{sets} ({set:?}) done; {}/{} scenarios; {:.0} s elapsed",
                sc.name,
                j + 1,
                si,
                scenarios.len(),
                started.elapsed().as_secs_f64()
            ));
        }
        let scenes = &runs[0].scenes;
        let mut distinct = scenes.clone();
        distinct.sort();
        distinct.dedup();
        let of = scene_clusters(sc, &distinct);
        let folds: Vec<String> = scenes.iter().map(|n| of[n].clone()).collect();
        let mut folds_distinct = folds.clone();
        folds_distinct.sort();
        folds_distinct.dedup();
        let mut rates = ScenarioRates {
            scenario: sc.name.clone(),
            rows: runs[0].rows.iter().map(|r| r.0.clone()).collect(),
            scenes: distinct.len(),
            clusters: folds_distinct.len(),
            rates: Rates::default(),
            per_metric: BTreeMap::new(),
            methods: vec![Rates::default(); METHODS.len()],
        };
        for (ri, (row, _)) in runs[0].rows.iter().enumerate() {
            for i in 0..sets {
                for j in i + 1..sets {
                    for m in PAIRED_RUN_METRICS {
                        let vals = |k: usize| -> Vec<Vec<Option<f64>>> {
                            runs[k].rows[ri]
                                .1
                                .iter()
                                .map(|eps| eps.iter().map(|e| m.of_episode(e)).collect())
                                .collect()
                        };
                        let (a, b) = (vals(i), vals(j));
                        let ours = pair_test(&a, &b, &folds, scenes, true);
                        if ours.n == 0 {
                            continue;
                        }
                        let by_scene = pair_test(&a, &b, scenes, scenes, true);
                        let (boot_ci, boot_v) = bootstrap_verdict(&a, &b, scenes);
                        let boot_v = if distinct.len() < MIN_SCENES_FOR_VERDICT {
                            Verdict::TooFewScenes
                        } else {
                            boot_v
                        };
                        let judged = [
                            (ours.verdict.holds(), excludes(ours.ci95)),
                            (by_scene.verdict.holds(), excludes(by_scene.ci95)),
                            (boot_v.holds(), excludes(boot_ci)),
                        ];
                        for (k, (h, x)) in judged.iter().enumerate() {
                            rates.methods[k].add(*h, *x);
                            all_methods[k].add(*h, *x);
                        }
                        let (h, x) = judged[0];
                        rates.rates.add(h, x);
                        rates.per_metric.entry(m).or_default().add(h, x);
                        all.add(h, x);
                        all_metric.entry(m).or_default().add(h, x);
                        cases.push(NullCase {
                            scenario: sc.name.clone(),
                            row: row.clone(),
                            metric: m,
                            sets: [i, j],
                            mean_diff: ours.mean_diff,
                            ci95: ours.ci95,
                            p_value: ours.p_value,
                            verdict: ours.verdict,
                            bootstrap_ci95: boot_ci,
                            bootstrap_verdict: boot_v,
                        });
                    }
                }
            }
        }
        per_scenario.push(rates);
    }
    let goal_met = all.comparisons >= GOAL_COMPARISONS && all.false_holds_rate <= GOAL_FALSE_HOLDS;
    Ok(CalibrationReport {
        format: CALIBRATION_FORMAT.into(),
        method: super::verdicts::METHOD.into(),
        seed_sets: sets,
        comparisons: all.comparisons,
        false_holds_rate: all.false_holds_rate,
        excludes_zero_rate: all.excludes_zero_rate,
        goal: format!(
            "false holds ≤ {:.0}% over at least {GOAL_COMPARISONS} null comparisons",
            100.0 * GOAL_FALSE_HOLDS
        ),
        goal_met,
        per_metric: all_metric,
        methods: METHODS
            .iter()
            .map(|m| m.to_string())
            .zip(all_methods)
            .collect(),
        scenarios: per_scenario,
        cases,
    })
}

fn pct(r: &Rates) -> String {
    format!(
        "{:>5.1}% ({}/{})  {:>5.1}% ({}/{})",
        100.0 * r.false_holds_rate,
        r.false_holds,
        r.comparisons,
        100.0 * r.excludes_zero_rate,
        r.excludes_zero,
        r.comparisons
    )
}

/// The stdout table of a calibration.
pub fn render_calibration(r: &CalibrationReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "A/A calibration: every learned row against itself under {} disjoint seed sets; the true difference is 0",
        r.seed_sets
    );
    let _ = writeln!(
        out,
        "{:<60} {:<22} {}",
        "method", "false holds", "interval excludes 0"
    );
    for (name, rates) in &r.methods {
        let _ = writeln!(out, "{name:<60} {}", pct(rates));
    }
    let _ = writeln!(out, "\nper scenario (the project's method):");
    for s in &r.scenarios {
        let _ = writeln!(
            out,
            "  {:<44} {} scenes, {} clusters, rows {}: {}",
            s.scenario,
            s.scenes,
            s.clusters,
            s.rows.join(", "),
            pct(&s.rates)
        );
    }
    let _ = writeln!(out, "\nper metric (the project's method):");
    for (m, rates) in &r.per_metric {
        let _ = writeln!(out, "  {:<22} {}", m.name(), pct(rates));
    }
    let _ = writeln!(
        out,
        "\ngoal: {}: {}",
        r.goal,
        if r.goal_met { "met" } else { "NOT met" }
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_sets_are_disjoint_shifts() {
        let s = [0, 1, 2, 3, 4];
        assert_eq!(seed_set(&s, 0).unwrap(), vec![0, 1, 2, 3, 4]);
        assert_eq!(seed_set(&s, 2).unwrap(), vec![10, 11, 12, 13, 14]);
        assert_eq!(seed_set(&[3, 7], 1).unwrap(), vec![8, 12]);
        assert!(seed_set(&[u64::MAX - 1, u64::MAX], 1).is_err());
    }

    #[test]
    fn rates_count_holds_and_exclusions() {
        let mut r = Rates::default();
        r.add(true, true);
        r.add(false, true);
        r.add(false, false);
        r.add(false, false);
        assert_eq!((r.comparisons, r.false_holds, r.excludes_zero), (4, 1, 2));
        assert_eq!((r.false_holds_rate, r.excludes_zero_rate), (0.25, 0.5));
    }
}
