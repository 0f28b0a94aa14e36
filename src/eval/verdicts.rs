//! The verdicts of a closed-loop run: which row pairs are compared on which metrics (the
//! scenario's `[verdicts]`), the paired test of each on the same episodes
//! ([`pair_test`]: a t-interval over seed × cluster cells that carries scene and training-seed
//! noise, docs/metrics.md), Holm's adjustment over the primary family, and the same tests on
//! the replicate seed set (`planner.replicate_seeds`).

use anyhow::{Result, bail};

use super::scenario::VerdictSpec;
use crate::metrics::{EpisodeMetrics, Metric};
use crate::output::report::{Family, PairedEpisodes, Replication, VerdictRules};
use crate::util::stats::{MIN_SCENES_FOR_VERDICT, PairTest, decide_family, pair_test};

/// The metrics every comparison tests (gap_final is left out: it is d_final minus the
/// open-loop counterpart's, which barely moves, so it repeats d_final's verdict).
pub const PAIRED_RUN_METRICS: [Metric; 9] = [
    Metric::DMean,
    Metric::DFinal,
    Metric::DLatMean,
    Metric::DLatFinal,
    Metric::DLonMean,
    Metric::TimeToDivergence,
    Metric::CollisionRate,
    Metric::OffroadRate,
    Metric::StallRate,
];

/// The method of every closed-loop verdict, as the reports state it.
pub const METHOD: &str = "95% t-intervals over clusters (folds in cross-validation, else scenes) × training seeds, two-way random effects with Satterthwaite df; a verdict needs 6 scenes, p < 0.05 (Holm-adjusted in the primary family) and 4 of 5 seeds agreeing";

/// One report row's per-seed, per-episode metrics (every row over the same episodes).
pub struct RowEpisodes<'a> {
    pub name: &'a str,
    /// The row has training seeds (a learned row); baselines and the expert have one list.
    pub seeded: bool,
    /// The scenario's seeds (`planner.seeds`).
    pub main: &'a [Vec<EpisodeMetrics>],
    /// The replicate seeds' (`planner.replicate_seeds`); empty for unseeded rows.
    pub replicate: &'a [Vec<EpisodeMetrics>],
}

/// Each seed's value of `m` for every episode.
fn values(seeds: &[Vec<EpisodeMetrics>], m: Metric) -> Vec<Vec<Option<f64>>> {
    seeds
        .iter()
        .map(|eps| eps.iter().map(|e| m.of_episode(e)).collect())
        .collect()
}

/// The compared `(row, reference)` indices: the declared comparisons, else every row
/// against the first.
pub fn comparisons(spec: &VerdictSpec, names: &[&str]) -> Result<Vec<(usize, usize)>> {
    let Some(pairs) = &spec.comparisons else {
        return Ok((1..names.len()).map(|i| (i, 0)).collect());
    };
    let index = |n: &str| {
        names.iter().position(|x| *x == n).ok_or_else(|| {
            anyhow::anyhow!(
                "verdicts.comparisons names the row {n:?}, which this scenario does not have (rows: {})",
                names.join(", ")
            )
        })
    };
    pairs
        .iter()
        .map(|[a, b]| Ok((index(a)?, index(b)?)))
        .collect()
}

/// Every comparison on every paired metric, with its family, its verdict and (with
/// replicate seeds) its replication; plus the rules the report states.
///
/// `clusters[e]` and `scenes[e]` are episode `e`'s cluster (its fold in cross-validation,
/// else its scene) and scene.
pub fn paired_episodes(
    rows: &[RowEpisodes<'_>],
    clusters: &[String],
    scenes: &[String],
    spec: &VerdictSpec,
    replicate_seeds: &[u64],
) -> Result<(Vec<PairedEpisodes>, VerdictRules)> {
    let names: Vec<&str> = rows.iter().map(|r| r.name).collect();
    let pairs = comparisons(spec, &names)?;
    let test = |r: &RowEpisodes, b: &RowEpisodes, m: Metric, replicate: bool| -> PairTest {
        let side = |x: &RowEpisodes| {
            if replicate && x.seeded {
                values(x.replicate, m)
            } else {
                values(x.main, m)
            }
        };
        pair_test(&side(r), &side(b), clusters, scenes, r.seeded || b.seeded)
    };
    let mut out = Vec::new();
    let mut primary = Vec::new();
    for &(i, j) in &pairs {
        let (r, b) = (&rows[i], &rows[j]);
        if r.main.is_empty() || b.main.is_empty() {
            bail!("rows {} and {} have no episodes to compare", r.name, b.name);
        }
        for m in PAIRED_RUN_METRICS {
            let t = test(r, b, m, false);
            if t.n == 0 {
                continue;
            }
            let replicated = !replicate_seeds.is_empty()
                && (r.seeded || b.seeded)
                && [r, b].iter().all(|x| !x.seeded || !x.replicate.is_empty());
            let replication = replicated.then(|| Replication {
                seeds: replicate_seeds.to_vec(),
                test: test(r, b, m, true),
                replicated: false,
            });
            primary.push(spec.primary.contains(&m));
            out.push(PairedEpisodes {
                planner: r.name.to_string(),
                baseline: b.name.to_string(),
                metric: m,
                family: Family::Exploratory,
                test: t,
                replication,
            });
        }
    }
    for (p, &on) in out.iter_mut().zip(&primary) {
        if on {
            p.family = Family::Primary;
        }
    }
    decide_family(
        &mut out.iter_mut().map(|p| &mut p.test).collect::<Vec<_>>(),
        &primary,
    );
    // The replicates' own family: the same comparisons on the other seeds.
    let with_rep: Vec<bool> = out.iter().map(|p| p.replication.is_some()).collect();
    let rep_primary: Vec<bool> = primary
        .iter()
        .zip(&with_rep)
        .filter(|(_, r)| **r)
        .map(|(p, _)| *p)
        .collect();
    decide_family(
        &mut out
            .iter_mut()
            .filter_map(|p| p.replication.as_mut().map(|q| &mut q.test))
            .collect::<Vec<_>>(),
        &rep_primary,
    );
    for p in &mut out {
        let v = p.test.verdict;
        if let Some(q) = &mut p.replication {
            q.replicated = q.test.verdict == v;
        }
    }
    let rules = VerdictRules {
        method: METHOD.into(),
        primary: spec.primary.clone(),
        comparisons: pairs
            .iter()
            .map(|&(i, j)| [names[i].to_string(), names[j].to_string()])
            .collect(),
        replicate_seeds: replicate_seeds.to_vec(),
        min_scenes: MIN_SCENES_FOR_VERDICT,
    };
    Ok((out, rules))
}
