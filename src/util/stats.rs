//! Deterministic summary statistics and bootstrap confidence intervals over `f64` samples.
//!
//! # Non-finite values
//!
//! NaN **propagates**: [`mean`], [`std`], [`median`], [`percentile`] and every field of
//! [`summarize`] except `n` are NaN as soon as one input is NaN (like numpy without the
//! `nan*` functions), so a broken metric is visible rather than silently dropped. ±∞ are
//! ordinary values (a mean containing +∞ is +∞; `+∞ − ∞` style results are NaN). To summarise
//! only the finite values, use [`summarize_finite`], which also reports how many were dropped.
//!
//! Empty input: `mean`, `median`, `percentile`, `min`, `max` are NaN; `std` is 0 for n < 2.
//! [`Summary`] serialises NaN as JSON `null` (serde_json's behaviour) and reads `null` back as
//! NaN, so summaries of empty or NaN data round-trip.
//!
//! All functions are deterministic: summation is sequential in input order and sorting uses
//! [`f64::total_cmp`]. Bootstrap resampling uses `StdRng::seed_from_u64(seed)`, so results are
//! identical byte for byte for a given seed and input (with the same `rand` version).

use anyhow::{Result, bail};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Deserializer, Serialize};

/// Arithmetic mean (sequential sum / n). NaN for empty input.
pub fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Sample standard deviation (divisor n − 1, two-pass). 0 for fewer than 2 values.
pub fn std(xs: &[f64]) -> f64 {
    if xs.len() < 2 {
        return if xs.iter().any(|x| x.is_nan()) {
            f64::NAN
        } else {
            0.0
        };
    }
    let m = mean(xs);
    let ss: f64 = xs.iter().map(|x| (x - m) * (x - m)).sum();
    (ss / (xs.len() - 1) as f64).sqrt()
}

/// Median (50th percentile with linear interpolation). NaN for empty input.
pub fn median(xs: &[f64]) -> f64 {
    percentile(xs, 50.0)
}

/// Percentile `q` in **percent** (0–100) with linear interpolation between order statistics,
/// numpy's default (`method="linear"`): the value at virtual index `(q/100)·(n − 1)` of the
/// sorted data. NaN for empty input, any NaN value, or `q` outside [0, 100] / NaN.
pub fn percentile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() || !(0.0..=100.0).contains(&q) || xs.iter().any(|x| x.is_nan()) {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    percentile_sorted(&v, q)
}

/// [`percentile`] on data already sorted ascending and free of NaN (not checked).
fn percentile_sorted(v: &[f64], q: f64) -> f64 {
    let n = v.len();
    let h = (q / 100.0) * (n - 1) as f64;
    let lo = (h.floor() as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let t = h - lo as f64;
    let (a, b) = (v[lo], v[hi]);
    if t == 0.0 || a == b {
        return a;
    }
    // numpy's _lerp: a + (b − a)·t, computed from the upper end when t ≥ 0.5.
    let d = b - a;
    if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        a + d * t
    }
}

fn nan_from_null<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Summary of a sample. `n` counts all values given; see the module docs for NaN handling.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub n: usize,
    #[serde(deserialize_with = "nan_from_null")]
    pub mean: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub median: f64,
    /// 90th percentile (linear interpolation).
    #[serde(deserialize_with = "nan_from_null")]
    pub p90: f64,
    /// Sample standard deviation (n − 1).
    #[serde(deserialize_with = "nan_from_null")]
    pub std: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub min: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub max: f64,
}

/// Summarise all values; a single NaN makes every field but `n` NaN.
pub fn summarize(xs: &[f64]) -> Summary {
    let n = xs.len();
    if n == 0 || xs.iter().any(|x| x.is_nan()) {
        let nan = f64::NAN;
        let std = if n == 0 { 0.0 } else { nan };
        return Summary {
            n,
            mean: nan,
            median: nan,
            p90: nan,
            std,
            min: nan,
            max: nan,
        };
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    Summary {
        n,
        mean: mean(xs),
        median: percentile_sorted(&v, 50.0),
        p90: percentile_sorted(&v, 90.0),
        std: std(xs),
        min: v[0],
        max: v[n - 1],
    }
}

/// Summarise only the finite values; returns the summary and the number of non-finite values
/// (NaN, ±∞) that were left out.
pub fn summarize_finite(xs: &[f64]) -> (Summary, usize) {
    let finite: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    let dropped = xs.len() - finite.len();
    (summarize(&finite), dropped)
}

/// Percentile-bootstrap confidence interval of the mean: `(mean, lo, hi)` where `mean` is the
/// sample mean and `[lo, hi]` the central `level` (e.g. 0.95) interval of `n_resamples`
/// resampled means (resampling with replacement, n draws each, indices from
/// `StdRng::seed_from_u64(seed)`), using [`percentile`]'s interpolation.
///
/// Never panics: empty input gives `(NaN, NaN, NaN)`; `n_resamples == 0` or `level` outside
/// (0, 1) give NaN bounds; NaN values propagate.
pub fn bootstrap_mean_ci(xs: &[f64], n_resamples: usize, seed: u64, level: f64) -> (f64, f64, f64) {
    let m = mean(xs);
    if xs.is_empty() || n_resamples == 0 || !(level > 0.0 && level < 1.0) || m.is_nan() {
        return (m, f64::NAN, f64::NAN);
    }
    let n = xs.len();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut means = Vec::with_capacity(n_resamples);
    for _ in 0..n_resamples {
        let mut s = 0.0;
        for _ in 0..n {
            // Sample a u64 index (not usize) so the stream is platform-independent.
            s += xs[rng.random_range(0..n as u64) as usize];
        }
        means.push(s / n as f64);
    }
    if means.iter().any(|x| x.is_nan()) {
        // +∞ and −∞ in one sample.
        return (m, f64::NAN, f64::NAN);
    }
    means.sort_by(f64::total_cmp);
    let alpha = (1.0 - level) / 2.0;
    (
        m,
        percentile_sorted(&means, 100.0 * alpha),
        percentile_sorted(&means, 100.0 * (1.0 - alpha)),
    )
}

/// Paired bootstrap CI of the mean difference `a[i] − b[i]`: `(mean diff, lo, hi)`, as
/// [`bootstrap_mean_ci`] on the per-pair differences. Errors when the lengths differ or
/// `level` is outside (0, 1); empty input gives NaNs.
pub fn paired_diff_ci(
    a: &[f64],
    b: &[f64],
    n_resamples: usize,
    seed: u64,
    level: f64,
) -> Result<(f64, f64, f64)> {
    if a.len() != b.len() {
        bail!(
            "paired_diff_ci: length mismatch ({} vs {} values)",
            a.len(),
            b.len()
        );
    }
    if !(level > 0.0 && level < 1.0) {
        bail!("paired_diff_ci: level must be in (0, 1), got {level}");
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    Ok(bootstrap_mean_ci(&d, n_resamples, seed, level))
}

/// Cluster (block) bootstrap CI of the mean of `values`, where `clusters[i]` names the cluster
/// of `values[i]` (e.g. its scene): each resample draws as many clusters as there are, with
/// replacement, keeps all values of every drawn cluster together, and takes the mean of all
/// of them. Values in one cluster are not treated as independent, so overlapping episodes
/// of one scene count as one draw. Returns `(mean, lo, hi)` as [`bootstrap_mean_ci`] does;
/// NaN bounds for empty input, mismatched lengths, `n_resamples == 0` or `level` outside
/// (0, 1).
pub fn cluster_bootstrap_mean_ci<C: Ord>(
    values: &[f64],
    clusters: &[C],
    n_resamples: usize,
    seed: u64,
    level: f64,
) -> (f64, f64, f64) {
    let m = mean(values);
    if values.is_empty()
        || values.len() != clusters.len()
        || n_resamples == 0
        || !(level > 0.0 && level < 1.0)
        || m.is_nan()
    {
        return (m, f64::NAN, f64::NAN);
    }
    // Per cluster (in sorted cluster order): sum and count.
    let mut keyed: Vec<(&C, f64)> = clusters.iter().zip(values.iter().copied()).collect();
    keyed.sort_by(|a, b| a.0.cmp(b.0));
    let mut sums: Vec<(f64, f64)> = Vec::new();
    let mut last: Option<&C> = None;
    for (c, v) in keyed {
        if last != Some(c) {
            sums.push((0.0, 0.0));
            last = Some(c);
        }
        let e = sums.last_mut().expect("pushed");
        e.0 += v;
        e.1 += 1.0;
    }
    let k = sums.len();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut means = Vec::with_capacity(n_resamples);
    for _ in 0..n_resamples {
        let (mut s, mut n) = (0.0, 0.0);
        for _ in 0..k {
            let (cs, cn) = sums[rng.random_range(0..k as u64) as usize];
            s += cs;
            n += cn;
        }
        means.push(s / n);
    }
    if means.iter().any(|x| x.is_nan()) {
        return (m, f64::NAN, f64::NAN);
    }
    means.sort_by(f64::total_cmp);
    let alpha = (1.0 - level) / 2.0;
    (
        m,
        percentile_sorted(&means, 100.0 * alpha),
        percentile_sorted(&means, 100.0 * (1.0 - alpha)),
    )
}

/// Seeds needed before a difference may hold (the project's standard: at least 5).
pub const MIN_SEEDS_FOR_VERDICT: usize = 5;
/// Share of seeds that must agree in sign with the mean difference (4 of 5).
pub const SEED_AGREEMENT: f64 = 0.8;
/// Scenes needed before a difference may hold: with fewer, no interval over scenes is
/// trustworthy (with 2 clusters a percentile interval is just [min, max] of the two means).
pub const MIN_SCENES_FOR_VERDICT: usize = 6;
/// Family-wise (primary, Holm) and per-comparison (exploratory) error level.
pub const ALPHA: f64 = 0.05;

/// The seed × cluster cells of a paired difference (row − reference on the same episodes):
/// `values[k][g]` is the mean difference of training seed `k` over the episodes of cluster
/// `g`, and `weights[g]` the number of those episodes. A cluster is what shares a trained
/// network within a seed and is sampled as a unit: the scene, or the fold in
/// cross-validation (the scenes of a fold are driven by one network per seed).
#[derive(Clone, Debug, PartialEq)]
pub struct Cells {
    pub values: Vec<Vec<f64>>,
    pub weights: Vec<f64>,
}

impl Cells {
    /// Cells from per-seed, per-episode differences (`diffs[k][e]`, `None` where the episode
    /// has no value) and each episode's cluster. An episode without a value in some seed is
    /// left out of every seed, so the cells stay paired. Clusters are ordered by key.
    pub fn from_episodes<C: Ord + Clone>(diffs: &[Vec<Option<f64>>], clusters: &[C]) -> Cells {
        let keep: Vec<usize> = (0..clusters.len())
            .filter(|&e| diffs.iter().all(|d| d.get(e).copied().flatten().is_some()))
            .collect();
        let mut keys: Vec<C> = keep.iter().map(|&e| clusters[e].clone()).collect();
        keys.sort();
        keys.dedup();
        let index = |c: &C| keys.binary_search(c).expect("a listed cluster");
        let mut weights = vec![0.0; keys.len()];
        for &e in &keep {
            weights[index(&clusters[e])] += 1.0;
        }
        let values = diffs
            .iter()
            .map(|d| {
                let mut sums = vec![0.0; keys.len()];
                for &e in &keep {
                    sums[index(&clusters[e])] += d[e].expect("kept");
                }
                sums.iter().zip(&weights).map(|(s, w)| s / w).collect()
            })
            .collect();
        Cells { values, weights }
    }
    pub fn seeds(&self) -> usize {
        self.values.len()
    }
    pub fn clusters(&self) -> usize {
        self.weights.len()
    }
    /// Paired episodes in the cells.
    pub fn episodes(&self) -> usize {
        self.weights.iter().sum::<f64>() as usize
    }
    /// The episode-weighted mean difference of every seed.
    pub fn per_seed(&self) -> Vec<f64> {
        let total: f64 = self.weights.iter().sum();
        self.values
            .iter()
            .map(|row| {
                row.iter()
                    .zip(&self.weights)
                    .map(|(v, w)| v * w)
                    .sum::<f64>()
                    / total
            })
            .collect()
    }
    /// The episode-weighted mean over seeds and clusters: the mean over every paired
    /// episode of its seed-averaged difference.
    pub fn mean(&self) -> f64 {
        mean(&self.per_seed())
    }
}

/// A two-sided interval of a mean difference and its test of 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    #[serde(deserialize_with = "nan_from_null")]
    pub mean: f64,
    /// Standard error.
    #[serde(deserialize_with = "nan_from_null")]
    pub se: f64,
    /// Degrees of freedom of the t reference (Satterthwaite).
    #[serde(deserialize_with = "nan_from_null")]
    pub df: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub lo: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub hi: f64,
    /// Two-sided p-value of "the mean difference is 0".
    #[serde(deserialize_with = "nan_from_null")]
    pub p: f64,
}

impl Interval {
    fn undefined(mean: f64) -> Interval {
        Interval {
            mean,
            se: f64::NAN,
            df: f64::NAN,
            lo: f64::NAN,
            hi: f64::NAN,
            p: f64::NAN,
        }
    }
    /// `mean ± t(df)·se` at `level`, and the p-value of 0.
    fn from_t(mean: f64, se: f64, df: f64, level: f64) -> Interval {
        if !(se.is_finite() && df.is_finite() && df > 0.0 && mean.is_finite()) {
            return Interval::undefined(mean);
        }
        if se == 0.0 {
            // No variation at all: the difference is exact.
            let p = if mean == 0.0 { 1.0 } else { 0.0 };
            return Interval {
                mean,
                se,
                df,
                lo: mean,
                hi: mean,
                p,
            };
        }
        let q = t_quantile(0.5 + level / 2.0, df);
        Interval {
            mean,
            se,
            df,
            lo: mean - q * se,
            hi: mean + q * se,
            p: t_two_sided_p(mean / se, df),
        }
    }
}

/// The `p` quantile of Student's t with `df` degrees of freedom (statrs).
pub fn t_quantile(p: f64, df: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    match StudentsT::new(0.0, 1.0, df) {
        Ok(t) => t.inverse_cdf(p),
        Err(_) => f64::NAN,
    }
}

/// Two-sided p-value of a t statistic with `df` degrees of freedom.
pub fn t_two_sided_p(t: f64, df: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    match StudentsT::new(0.0, 1.0, df) {
        Ok(d) => (2.0 * d.sf(t.abs())).min(1.0),
        Err(_) => f64::NAN,
    }
}

/// The interval of the mean difference of seed × cluster [`Cells`] that carries both the
/// scene (cluster) noise and the training-seed noise.
///
/// Model: cell `y[k][g] = μ + a_g + b_k + e_kg`, with independent random effects of the
/// cluster (`a`: which scenes were drawn), of the seed (`b`: a network's behaviour shared by
/// every cluster it drives) and of their interaction (`e`: in cross-validation, the network
/// of one seed and fold). The variance of the mean over K seeds and G clusters with weights
/// `w` (Σw = 1, H = 1/Σw²) is σa²/H + σb²/K + σe²/(KH). Its unbiased two-way ANOVA estimate
/// from the cells' mean squares (MSG over clusters, MSK over seeds, MSE residual) is
/// `MSG/(KH) + MSK/(GK) − MSE/(GK)`, floored at the residual part MSE/(KH) (the variance
/// is at least that of the interaction alone); the t reference takes Satterthwaite's
/// degrees of freedom for that linear combination of mean squares. With one seed (or rows
/// without seeds) it is the cluster-level t-interval: the cluster-robust (CR1) variance
/// G/(G − 1)·Σ w_g²(y_g − ȳ)² with G − 1 degrees of freedom.
///
/// Needs at least 2 clusters; `NaN` fields otherwise, or for non-finite cells.
pub fn two_way_interval(cells: &Cells, level: f64) -> Interval {
    let (k, g) = (cells.seeds(), cells.clusters());
    let m = cells.mean();
    if k == 0
        || g < 2
        || !(level > 0.0 && level < 1.0)
        || cells.values.iter().flatten().any(|v| !v.is_finite())
    {
        return Interval::undefined(m);
    }
    let total: f64 = cells.weights.iter().sum();
    let h = 1.0
        / cells
            .weights
            .iter()
            .map(|w| (w / total).powi(2))
            .sum::<f64>();
    let (kf, gf) = (k as f64, g as f64);
    // Unweighted two-way ANOVA of the cells.
    let grand = cells.values.iter().flatten().sum::<f64>() / (kf * gf);
    let col: Vec<f64> = (0..g)
        .map(|j| cells.values.iter().map(|r| r[j]).sum::<f64>() / kf)
        .collect();
    let row: Vec<f64> = cells
        .values
        .iter()
        .map(|r| r.iter().sum::<f64>() / gf)
        .collect();
    if k == 1 {
        // The cluster-robust (CR1) variance of the weighted mean of the cluster means.
        let var = gf / (gf - 1.0)
            * cells.values[0]
                .iter()
                .zip(&cells.weights)
                .map(|(y, w)| (w / total).powi(2) * (y - m).powi(2))
                .sum::<f64>();
        return Interval::from_t(m, var.sqrt(), gf - 1.0, level);
    }
    let msg = kf * col.iter().map(|c| (c - grand).powi(2)).sum::<f64>() / (gf - 1.0);
    let msk = gf * row.iter().map(|r| (r - grand).powi(2)).sum::<f64>() / (kf - 1.0);
    let mut sse = 0.0;
    for (i, r) in cells.values.iter().enumerate() {
        for (j, v) in r.iter().enumerate() {
            sse += (v - row[i] - col[j] + grand).powi(2);
        }
    }
    let dfe = (gf - 1.0) * (kf - 1.0);
    let mse = sse / dfe;
    // (coefficient, mean square, its degrees of freedom)
    let terms = [
        (1.0 / (kf * h), msg, gf - 1.0),
        (1.0 / (gf * kf), msk, kf - 1.0),
        (-1.0 / (gf * kf), mse, dfe),
    ];
    let var: f64 = terms.iter().map(|(c, v, _)| c * v).sum();
    let floor = mse / (kf * h);
    let (var, df) = if var > floor {
        let den: f64 = terms.iter().map(|(c, v, d)| (c * v).powi(2) / d).sum();
        (var, var * var / den)
    } else {
        (floor, dfe)
    };
    Interval::from_t(m, var.sqrt(), df, level)
}

/// Holm's step-down adjustment of p-values (family-wise error control), in input order:
/// the i-th smallest p is multiplied by (m − i + 1), made monotone, and capped at 1. NaN
/// p-values stay NaN and do not count in m.
pub fn holm(p: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..p.len()).filter(|&i| !p[i].is_nan()).collect();
    order.sort_by(|&a, &b| p[a].total_cmp(&p[b]).then(a.cmp(&b)));
    let m = order.len();
    let mut out = vec![f64::NAN; p.len()];
    let mut running: f64 = 0.0;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((m - rank) as f64 * p[i]).min(1.0));
        out[i] = running;
    }
    out
}

fn nan_pair_from_null<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<[f64; 2], D::Error> {
    let v = <[Option<f64>; 2]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

/// A paired test of a row against a reference on the same units (closed-loop episodes or
/// open-loop windows): the mean difference, its [`two_way_interval`] over seed × cluster
/// [`Cells`], its p-value (Holm-adjusted within the primary family) and the verdict.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairTest {
    /// Paired units.
    pub n: usize,
    /// Distinct scenes of the units (a verdict needs [`MIN_SCENES_FOR_VERDICT`]).
    pub scenes: usize,
    /// Clusters of the interval: folds in cross-validation (a fold's scenes share one network
    /// per seed), scenes otherwise.
    pub clusters: usize,
    /// Seed pairs (1 when neither row has training seeds).
    pub seed_pairs: usize,
    /// Mean over units of (row − reference), each unit averaged over the seeds.
    #[serde(deserialize_with = "nan_from_null")]
    pub mean_diff: f64,
    /// 95% interval carrying scene and seed noise; not adjusted for multiplicity.
    #[serde(deserialize_with = "nan_pair_from_null")]
    pub ci95: [f64; 2],
    #[serde(deserialize_with = "nan_from_null")]
    pub se: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub df: f64,
    /// Two-sided p-value of "no difference".
    #[serde(deserialize_with = "nan_from_null")]
    pub p_value: f64,
    /// Holm-adjusted p-value within the scenario's primary family; `None`: exploratory.
    pub p_holm: Option<f64>,
    /// The mean difference seed by seed (empty when neither row has training seeds).
    pub per_seed: Vec<f64>,
    pub verdict: Verdict,
}

/// The per-unit differences of two rows' per-seed values (`row[k][e]`), seeds paired by
/// index; a row with one value list (no seeds) is paired with every seed of the other.
fn seed_paired_diffs(
    row: &[Vec<Option<f64>>],
    reference: &[Vec<Option<f64>>],
) -> Vec<Vec<Option<f64>>> {
    let k = match (row.len(), reference.len()) {
        (1, b) => b,
        (a, 1) => a,
        (a, b) => a.min(b),
    };
    (0..k)
        .map(|i| {
            let (a, b) = (
                &row[i.min(row.len() - 1)],
                &reference[i.min(reference.len() - 1)],
            );
            a.iter().zip(b).map(|(x, y)| Some((*x)? - (*y)?)).collect()
        })
        .collect()
}

/// The paired test of `row` against `reference` (per seed, per unit; both with at least one
/// value list over the same units), with each unit's cluster and scene. `seeded`: one of
/// the rows has training seeds, so the seeds must agree for a verdict. The verdict is the
/// per-comparison one; [`decide_family`] adjusts the primary family.
pub fn pair_test<C: Ord + Clone, S: Ord + Clone>(
    row: &[Vec<Option<f64>>],
    reference: &[Vec<Option<f64>>],
    clusters: &[C],
    scenes: &[S],
    seeded: bool,
) -> PairTest {
    let diffs = seed_paired_diffs(row, reference);
    let cells = Cells::from_episodes(&diffs, clusters);
    let mut kept: Vec<&S> = (0..scenes.len())
        .filter(|&e| diffs.iter().all(|d| d.get(e).copied().flatten().is_some()))
        .map(|e| &scenes[e])
        .collect();
    kept.sort();
    kept.dedup();
    let i = two_way_interval(&cells, 0.95);
    let per_seed = if seeded { cells.per_seed() } else { Vec::new() };
    PairTest {
        n: cells.episodes(),
        scenes: kept.len(),
        clusters: cells.clusters(),
        seed_pairs: cells.seeds(),
        mean_diff: i.mean,
        ci95: [i.lo, i.hi],
        se: i.se,
        df: i.df,
        p_value: i.p,
        p_holm: None,
        verdict: Verdict::of_test(i.p, i.mean, &per_seed, kept.len()),
        per_seed,
    }
}

/// Adjust a report's tests: Holm over those marked `primary` (their verdicts use the
/// adjusted p), the per-comparison p for the rest (exploratory).
pub fn decide_family(tests: &mut [&mut PairTest], primary: &[bool]) {
    let p: Vec<f64> = tests
        .iter()
        .zip(primary)
        .map(|(t, &on)| if on { t.p_value } else { f64::NAN })
        .collect();
    let adjusted = holm(&p);
    for ((t, &on), adj) in tests.iter_mut().zip(primary).zip(adjusted) {
        t.p_holm = on.then_some(adj);
        let p = if on { adj } else { t.p_value };
        t.verdict = Verdict::of_test(p, t.mean_diff, &t.per_seed, t.scenes);
    }
}

/// Whether a paired difference holds on the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The test rejects 0 with the mean above it, and the seeds agree: the row is higher.
    HoldsHigher,
    /// The test rejects 0 with the mean below it, and the seeds agree: the row is lower.
    HoldsLower,
    /// Anything else.
    NotDistinguishable,
    /// Fewer than [`MIN_SCENES_FOR_VERDICT`] scenes: the numbers stand, no verdict is drawn.
    TooFewScenes,
}

impl Verdict {
    /// A difference holds only if its 95% interval excludes 0, there are at least
    /// [`MIN_SEEDS_FOR_VERDICT`] seeds, and at least [`SEED_AGREEMENT`] of the per-seed mean
    /// differences have the sign of the interval. A difference with no seed variation (every
    /// row deterministic, `per_seed` empty) needs only the interval.
    pub fn judge(ci: [f64; 2], per_seed: &[f64]) -> Verdict {
        let side = if ci[0] > 0.0 {
            1.0
        } else if ci[1] < 0.0 {
            -1.0
        } else {
            return Verdict::NotDistinguishable;
        };
        Verdict::with_seeds(side, per_seed)
    }
    /// The verdict of a test: `p` (adjusted for the family where there is one) below
    /// [`ALPHA`], with the seeds agreeing on the sign of `mean` ([`Verdict::judge`]'s rule);
    /// [`Verdict::TooFewScenes`] below [`MIN_SCENES_FOR_VERDICT`] scenes, whatever the data.
    pub fn of_test(p: f64, mean: f64, per_seed: &[f64], scenes: usize) -> Verdict {
        if scenes < MIN_SCENES_FOR_VERDICT {
            return Verdict::TooFewScenes;
        }
        if !(p < ALPHA) || mean == 0.0 || !mean.is_finite() {
            return Verdict::NotDistinguishable;
        }
        Verdict::with_seeds(mean.signum(), per_seed)
    }
    fn with_seeds(side: f64, per_seed: &[f64]) -> Verdict {
        if !per_seed.is_empty() {
            let agree = per_seed.iter().filter(|d| **d * side > 0.0).count();
            let needed = (SEED_AGREEMENT * per_seed.len() as f64).ceil() as usize;
            if per_seed.len() < MIN_SEEDS_FOR_VERDICT || agree < needed {
                return Verdict::NotDistinguishable;
            }
        }
        if side > 0.0 {
            Verdict::HoldsHigher
        } else {
            Verdict::HoldsLower
        }
    }
    /// Words for tables ([`Verdict::TooFewScenes`] without its count; see [`Verdict::text`]).
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::HoldsHigher => "holds: higher",
            Verdict::HoldsLower => "holds: lower",
            Verdict::NotDistinguishable => "not distinguishable on this data",
            Verdict::TooFewScenes => "too few scenes for a verdict",
        }
    }
    /// Words for tables, with the scene count where there are too few.
    pub fn text(self, scenes: usize) -> String {
        match self {
            Verdict::TooFewScenes => format!("too few scenes ({scenes}) for a verdict"),
            v => v.as_str().to_string(),
        }
    }
    pub fn holds(self) -> bool {
        matches!(self, Verdict::HoldsHigher | Verdict::HoldsLower)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn known_values() {
        let xs = [1.0, 2.0, 3.0, 4.0];
        assert!(close(mean(&xs), 2.5));
        // Sample variance 5/3.
        assert!(close(std(&xs), (5.0f64 / 3.0).sqrt()));
        assert!(close(median(&xs), 2.5));
        // numpy.percentile([1,2,3,4], q): h = q/100·3.
        assert!(close(percentile(&xs, 0.0), 1.0));
        assert!(close(percentile(&xs, 25.0), 1.75));
        assert!(close(percentile(&xs, 90.0), 3.7));
        assert!(close(percentile(&xs, 100.0), 4.0));
        // Unsorted input, n = 5: h = 0.9·4 = 3.6 between 7 and 10 → 8.8; median 5.
        let ys = [10.0, 1.0, 7.0, 5.0, 3.0];
        assert!(close(percentile(&ys, 90.0), 8.8));
        assert!(close(percentile(&ys, 10.0), 1.8));
        assert!(close(median(&ys), 5.0));
        assert!(close(percentile(&[2.0], 37.0), 2.0));
        assert!(percentile(&xs, 101.0).is_nan() && percentile(&xs, -1.0).is_nan());
        let s = summarize(&ys);
        assert_eq!(s.n, 5);
        assert!(close(s.mean, 5.2) && close(s.median, 5.0) && close(s.p90, 8.8));
        assert!(close(s.min, 1.0) && close(s.max, 10.0));
        assert!(close(s.std, (48.8f64 / 4.0).sqrt()));
        assert_eq!(std(&[3.0]), 0.0);
        assert_eq!(std(&[]), 0.0);
    }

    #[test]
    fn nan_and_empty_policy() {
        assert!(mean(&[]).is_nan() && median(&[]).is_nan());
        let with_nan = [1.0, f64::NAN, 3.0];
        assert!(mean(&with_nan).is_nan() && std(&with_nan).is_nan() && median(&with_nan).is_nan());
        let s = summarize(&with_nan);
        assert_eq!(s.n, 3);
        assert!(
            s.mean.is_nan()
                && s.median.is_nan()
                && s.p90.is_nan()
                && s.min.is_nan()
                && s.max.is_nan()
        );
        let (s, dropped) = summarize_finite(&[1.0, f64::NAN, 3.0, f64::INFINITY]);
        assert_eq!((s.n, dropped), (2, 2));
        assert!(close(s.mean, 2.0));
        // Infinities are ordinary values in summarize.
        let s = summarize(&[1.0, f64::INFINITY]);
        assert_eq!(s.max, f64::INFINITY);
        assert_eq!(s.mean, f64::INFINITY);
        let e = summarize(&[]);
        assert_eq!(e.n, 0);
        assert!(e.mean.is_nan());
        // NaN round-trips through JSON as null.
        let json = serde_json::to_string(&e).unwrap();
        assert!(json.contains("\"mean\":null"), "{json}");
        let back: Summary = serde_json::from_str(&json).unwrap();
        assert_eq!(back.n, 0);
        assert!(back.mean.is_nan());
        let s = summarize(&[1.0, 2.0, 4.0]);
        let back: Summary = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn bootstrap_contains_mean_narrows_and_is_deterministic() {
        use rand::{RngExt, SeedableRng};
        let mut rng = StdRng::seed_from_u64(9);
        let big: Vec<f64> = (0..2000).map(|_| rng.random_range(0.0..10.0)).collect();
        let small = &big[..50];
        let (m_s, lo_s, hi_s) = bootstrap_mean_ci(small, 2000, 1, 0.95);
        let (m_b, lo_b, hi_b) = bootstrap_mean_ci(&big, 2000, 1, 0.95);
        assert!(lo_s < m_s && m_s < hi_s);
        assert!(lo_b < m_b && m_b < hi_b);
        assert!(
            hi_b - lo_b < 0.5 * (hi_s - lo_s),
            "{} vs {}",
            hi_b - lo_b,
            hi_s - lo_s
        );
        // Uniform(0, 10): σ ≈ 2.89, so the 95% half-width for n = 2000 is ≈ 0.127.
        assert!(((hi_b - lo_b) / 2.0 - 1.96 * 2.8868 / 2000f64.sqrt()).abs() < 0.03);
        // Same seed → identical bits; different seed → (almost surely) different bounds.
        let again = bootstrap_mean_ci(small, 2000, 1, 0.95);
        assert_eq!(again.1.to_bits(), lo_s.to_bits());
        assert_eq!(again.2.to_bits(), hi_s.to_bits());
        let other = bootstrap_mean_ci(small, 2000, 2, 0.95);
        assert!(other.1 != lo_s || other.2 != hi_s);
        // Higher level → wider interval.
        let (_, lo99, hi99) = bootstrap_mean_ci(small, 2000, 1, 0.99);
        assert!(lo99 <= lo_s && hi99 >= hi_s);
        // Degenerate inputs never panic.
        let (m, lo, hi) = bootstrap_mean_ci(&[], 100, 0, 0.95);
        assert!(m.is_nan() && lo.is_nan() && hi.is_nan());
        assert_eq!(bootstrap_mean_ci(&[4.0], 100, 0, 0.95), (4.0, 4.0, 4.0));
        assert!(bootstrap_mean_ci(&[1.0, 2.0], 0, 0, 0.95).1.is_nan());
        assert!(bootstrap_mean_ci(&[1.0, 2.0], 10, 0, 1.5).1.is_nan());
    }

    #[test]
    fn paired_diff() {
        let a = [3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        let b = [1.0, 2.5, 2.0, 4.5, 5.0, 5.5];
        let (m, lo, hi) = paired_diff_ci(&a, &b, 1000, 3, 0.9).unwrap();
        let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
        assert!(close(m, mean(&d)));
        assert!(lo <= m && m <= hi && lo >= 1.5 && hi <= 3.0);
        assert_eq!(
            paired_diff_ci(&a, &b, 1000, 3, 0.9).unwrap().1.to_bits(),
            lo.to_bits()
        );
        let e = paired_diff_ci(&a, &b[..3], 100, 0, 0.95).unwrap_err();
        assert!(e.to_string().contains("length mismatch"));
        assert!(paired_diff_ci(&a, &b, 100, 0, 0.0).is_err());
        // Identical samples: zero-width interval at 0.
        assert_eq!(
            paired_diff_ci(&a, &a, 100, 0, 0.95).unwrap(),
            (0.0, 0.0, 0.0)
        );
    }

    #[test]
    fn cluster_bootstrap_widens_with_clustered_values_and_is_zero_on_identical_rows() {
        // Two clusters of 50 identical values each: the pooled i.i.d. bootstrap sees 100
        // independent values, the cluster bootstrap only two draws.
        let mut values = vec![1.0; 50];
        values.extend(vec![3.0; 50]);
        let clusters: Vec<usize> = (0..100).map(|i| i / 50).collect();
        let (m, lo, hi) = cluster_bootstrap_mean_ci(&values, &clusters, 2000, 7, 0.95);
        let (m2, lo2, hi2) = bootstrap_mean_ci(&values, 2000, 7, 0.95);
        assert_eq!(m, m2);
        assert!(
            hi - lo > 3.0 * (hi2 - lo2),
            "cluster [{lo}, {hi}] vs iid [{lo2}, {hi2}]"
        );
        // With two clusters the resampled mean is 1, 2 or 3.
        assert!(lo <= 1.0 + 1e-12 && hi >= 3.0 - 1e-12, "[{lo}, {hi}]");
        // Identical rows: every paired difference is 0, and so is the interval.
        let zeros = vec![0.0; 40];
        let c: Vec<&str> = (0..40).map(|i| if i < 20 { "a" } else { "b" }).collect();
        assert_eq!(
            cluster_bootstrap_mean_ci(&zeros, &c, 500, 1, 0.95),
            (0.0, 0.0, 0.0)
        );
        // Deterministic for a seed; degenerate input gives NaN bounds.
        assert_eq!(
            cluster_bootstrap_mean_ci(&values, &clusters, 500, 3, 0.95),
            cluster_bootstrap_mean_ci(&values, &clusters, 500, 3, 0.95)
        );
        assert!(
            cluster_bootstrap_mean_ci(&values, &clusters[..3], 10, 0, 0.95)
                .1
                .is_nan()
        );
        assert!(
            cluster_bootstrap_mean_ci::<usize>(&[], &[], 10, 0, 0.95)
                .1
                .is_nan()
        );
    }

    /// Synthetic clustered paired differences with a known effect: `clusters` scenes of
    /// 8–24 episodes, `seeds` training seeds; per episode of seed k in scene g the difference
    /// is δ + a_g + b_k + e_kg + w (scene, seed, seed×scene and episode noise).
    fn clustered(
        rng: &mut StdRng,
        delta: f64,
        clusters: usize,
        seeds: usize,
        sd: [f64; 4],
    ) -> (Vec<Vec<Option<f64>>>, Vec<usize>) {
        use rand_distr::{Distribution, Normal};
        let n = |s: f64| Normal::new(0.0, s).unwrap();
        let a: Vec<f64> = (0..clusters).map(|_| n(sd[0]).sample(rng)).collect();
        let b: Vec<f64> = (0..seeds).map(|_| n(sd[1]).sample(rng)).collect();
        let sizes: Vec<usize> = (0..clusters).map(|_| rng.random_range(8..25)).collect();
        let scene: Vec<usize> = (0..clusters).flat_map(|g| vec![g; sizes[g]]).collect();
        let diffs = (0..seeds)
            .map(|k| {
                let e: Vec<f64> = (0..clusters).map(|_| n(sd[2]).sample(rng)).collect();
                scene
                    .iter()
                    .map(|&g| Some(delta + a[g] + b[k] + e[g] + n(sd[3]).sample(rng)))
                    .collect()
            })
            .collect();
        (diffs, scene)
    }

    #[test]
    fn the_t_reference_matches_tables() {
        assert!((t_quantile(0.975, 4.0) - 2.776_445).abs() < 1e-5);
        // scipy.stats.t.ppf(0.975, df)
        for (df, q) in [
            (1.5, 6.016_663),
            (9.0, 2.262_157),
            (30.0, 2.042_272),
            (1000.0, 1.962_339),
        ] {
            let got = t_quantile(0.975, df);
            assert!((got - q).abs() < 1e-5, "df {df}: {got} vs {q}");
        }
        assert!((t_two_sided_p(2.776_445, 4.0) - 0.05).abs() < 1e-6);
        assert_eq!(t_two_sided_p(0.0, 7.0), 1.0);
        assert!(t_quantile(0.975, 0.0).is_nan());
    }

    #[test]
    fn cells_average_episodes_per_seed_and_cluster_and_drop_unpaired_ones() {
        let diffs = vec![
            vec![Some(1.0), Some(3.0), Some(10.0), None],
            vec![Some(2.0), Some(2.0), Some(20.0), Some(5.0)],
        ];
        let c = Cells::from_episodes(&diffs, &["b", "b", "a", "a"]);
        // Cluster "a" keeps one episode (the other lacks a value in seed 0), "b" two.
        assert_eq!(c.weights, vec![1.0, 2.0]);
        assert_eq!(c.values, vec![vec![10.0, 2.0], vec![20.0, 2.0]]);
        assert_eq!((c.seeds(), c.clusters(), c.episodes()), (2, 2, 3));
        assert_eq!(c.per_seed(), vec![14.0 / 3.0, 24.0 / 3.0]);
        assert!((c.mean() - 19.0 / 3.0).abs() < 1e-12);
    }

    /// The share of `sims` intervals that cover δ.
    fn coverage(seed: u64, sims: usize, clusters: usize, seeds: usize, sd: [f64; 4]) -> f64 {
        let mut rng = StdRng::seed_from_u64(seed);
        let delta = 0.4;
        let covered = (0..sims)
            .filter(|_| {
                let (d, scene) = clustered(&mut rng, delta, clusters, seeds, sd);
                let i = two_way_interval(&Cells::from_episodes(&d, &scene), 0.95);
                i.lo <= delta && delta <= i.hi
            })
            .count();
        covered as f64 / sims as f64
    }

    #[test]
    fn the_two_way_interval_covers_a_known_effect_at_the_nominal_rate() {
        // 10 scenes × 5 seeds with scene, seed, interaction and episode noise: within ±2
        // points of 95% over 2,000 simulations (Monte Carlo s.e. 0.5 points).
        for (seed, sd) in [(1, [0.6, 0.4, 0.5, 1.5]), (2, [0.3, 0.6, 0.3, 1.0])] {
            let c = coverage(seed, 2000, 10, 5, sd);
            assert!((0.93..=0.97).contains(&c), "{sd:?}: coverage {c}");
        }
        // One seed (deterministic rows): the cluster-robust t-interval.
        let c = coverage(3, 2000, 10, 1, [0.6, 0.0, 0.5, 1.5]);
        assert!((0.93..=0.97).contains(&c), "one seed: coverage {c}");
    }

    #[test]
    fn the_scene_bootstrap_of_seed_means_misses_the_seed_noise() {
        // The interval this project used before: seed-averaged episodes, scenes resampled.
        // With seed noise it covers far below 95%, which the two-way interval does not.
        let mut rng = StdRng::seed_from_u64(4);
        let (delta, sims) = (0.4, 1000);
        let mut covered = [0usize; 2];
        for _ in 0..sims {
            let (d, scene) = clustered(&mut rng, delta, 10, 5, [0.2, 0.6, 0.3, 1.0]);
            let means: Vec<f64> = (0..scene.len())
                .map(|e| d.iter().map(|s| s[e].unwrap()).sum::<f64>() / d.len() as f64)
                .collect();
            let (_, lo, hi) = cluster_bootstrap_mean_ci(&means, &scene, 400, 1, 0.95);
            covered[0] += (lo <= delta && delta <= hi) as usize;
            let i = two_way_interval(&Cells::from_episodes(&d, &scene), 0.95);
            covered[1] += (i.lo <= delta && delta <= i.hi) as usize;
        }
        let [old, new] = covered.map(|c| c as f64 / sims as f64);
        assert!(old < 0.85, "scene bootstrap covered {old}");
        assert!((0.93..=0.97).contains(&new), "two-way covered {new}");
    }

    #[test]
    fn the_interval_is_undefined_below_two_clusters_and_exact_without_variation() {
        let one = Cells::from_episodes(&[vec![Some(1.0), Some(2.0)]], &[0, 0]);
        let i = two_way_interval(&one, 0.95);
        assert!(i.lo.is_nan() && i.p.is_nan() && (i.mean - 1.5).abs() < 1e-12);
        let flat = Cells::from_episodes(&[vec![Some(0.0); 4], vec![Some(0.0); 4]], &[0, 0, 1, 1]);
        let i = two_way_interval(&flat, 0.95);
        assert_eq!((i.lo, i.hi, i.p), (0.0, 0.0, 1.0));
        let nan = Cells::from_episodes(&[vec![Some(f64::NAN), Some(1.0)]], &[0, 1]);
        assert!(two_way_interval(&nan, 0.95).p.is_nan());
    }

    #[test]
    fn holm_adjusts_step_down_and_monotone() {
        let adj = holm(&[0.01, 0.04, 0.03, 0.005]);
        let want = [0.03, 0.06, 0.06, 0.02];
        for (a, w) in adj.iter().zip(want) {
            assert!((a - w).abs() < 1e-12, "{adj:?}");
        }
        assert_eq!(holm(&[0.6, 0.9]), vec![1.0, 1.0]);
        let with_nan = holm(&[0.01, f64::NAN]);
        assert!((with_nan[0] - 0.01).abs() < 1e-12 && with_nan[1].is_nan());
        assert!(holm(&[]).is_empty());
    }

    #[test]
    fn no_verdict_below_six_scenes() {
        let seeds = [-1.0; 5];
        assert_eq!(
            Verdict::of_test(1e-9, -1.0, &seeds, 5),
            Verdict::TooFewScenes
        );
        assert_eq!(Verdict::of_test(1e-9, -1.0, &seeds, 6), Verdict::HoldsLower);
        assert_eq!(
            Verdict::of_test(0.2, -1.0, &seeds, 6),
            Verdict::NotDistinguishable
        );
        assert_eq!(
            Verdict::of_test(f64::NAN, -1.0, &seeds, 9),
            Verdict::NotDistinguishable
        );
        assert_eq!(
            Verdict::of_test(1e-9, 1.0, &[1.0, 1.0, 1.0, -1.0, -1.0], 9),
            Verdict::NotDistinguishable
        );
        assert_eq!(
            Verdict::TooFewScenes.text(2),
            "too few scenes (2) for a verdict"
        );
        assert!(!Verdict::TooFewScenes.holds());
    }

    #[test]
    fn verdict_needs_the_interval_and_the_seeds() {
        let up = [0.2, 0.9];
        assert_eq!(
            Verdict::judge(up, &[0.3, 0.5, 0.6, 0.4, 0.1]),
            Verdict::HoldsHigher
        );
        assert_eq!(
            Verdict::judge(up, &[0.3, 0.5, 0.6, 0.4, -0.1]),
            Verdict::HoldsHigher
        );
        assert_eq!(
            Verdict::judge(up, &[0.3, 0.5, 0.6, -0.4, -0.1]),
            Verdict::NotDistinguishable
        );
        assert_eq!(
            Verdict::judge([-0.9, -0.1], &[-1.0; 5]),
            Verdict::HoldsLower
        );
        assert_eq!(
            Verdict::judge([-0.1, 0.4], &[1.0; 5]),
            Verdict::NotDistinguishable
        );
        // Too few seeds never hold; no seed variation at all needs only the interval.
        assert_eq!(Verdict::judge(up, &[0.5; 3]), Verdict::NotDistinguishable);
        assert_eq!(Verdict::judge(up, &[]), Verdict::HoldsHigher);
        assert_eq!(
            Verdict::judge([f64::NAN, f64::NAN], &[1.0; 5]),
            Verdict::NotDistinguishable
        );
    }
}
