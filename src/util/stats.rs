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

/// Whether a paired difference holds on the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The interval excludes 0 above it and the seeds agree: the row is higher.
    HoldsHigher,
    /// The interval excludes 0 below it and the seeds agree: the row is lower.
    HoldsLower,
    /// Anything else.
    NotDistinguishable,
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
    /// Words for tables.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::HoldsHigher => "holds: higher",
            Verdict::HoldsLower => "holds: lower",
            Verdict::NotDistinguishable => "not distinguishable on this data",
        }
    }
    pub fn holds(self) -> bool {
        self != Verdict::NotDistinguishable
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
