//! The partition point of time-sorted samples, found from a guess: samples in logs and
//! tracks are nearly evenly spaced, so the index a time's place between the first and the
//! last sample suggests is within a step or two of the answer, where a binary search takes
//! log₂ n unpredictable branches.

/// `if c { a } else { b }`, bit for bit, without a branch: through the values' bits, since
/// LLVM turns a float select (even `std::hint::select_unpredictable`) back into a branch,
/// which mispredicts where `c` is data-dependent (a grid walk's next axis, a running
/// minimum).
#[inline(always)]
pub fn pick_f64(c: bool, a: f64, b: f64) -> f64 {
    let m = (c as u64).wrapping_neg();
    f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// [`pick_f64`] for indices.
#[inline(always)]
pub fn pick_usize(c: bool, a: usize, b: usize) -> usize {
    let m = (c as usize).wrapping_neg();
    (a & m) | (b & !m)
}

/// Samples walked from the guess before falling back to a binary search.
const WALK: usize = 4;

/// `partition_point` of samples `0..n` whose times `t(i)` do not decrease, for a predicate
/// that holds for a prefix and switches at time `key` (`ti < key` or `ti <= key`): the one
/// index where `pred` stops holding, as a binary search finds it, started from the index
/// that `key`'s place between `t(0)` and `t(n − 1)` suggests.
#[inline]
pub fn partition_by_time(
    n: usize,
    t: impl Fn(usize) -> i64,
    key: i64,
    pred: impl Fn(i64) -> bool,
) -> usize {
    if n == 0 {
        return 0;
    }
    let g = guess(n, t(0), t(n - 1), key);
    let bisect = |mut lo: usize, mut hi: usize| {
        while lo < hi {
            let mid = (lo + hi) / 2;
            if pred(t(mid)) {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    };
    if pred(t(g)) {
        // The answer is above g.
        let limit = (g + 1 + WALK).min(n);
        let mut i = g + 1;
        while i < limit && pred(t(i)) {
            i += 1;
        }
        if i < limit || i == n {
            return i;
        }
        bisect(i, n)
    } else {
        // The answer is at or below g.
        let stop = g.saturating_sub(WALK);
        let mut i = g;
        while i > stop && !pred(t(i - 1)) {
            i -= 1;
        }
        if i > stop || i == 0 {
            return i;
        }
        bisect(0, i)
    }
}

/// The index `key`'s place between the first time `t0` and the last `t1` of `n ≥ 1`
/// samples suggests (clamped to `0..n`). Only a guess, so in f64, without an integer division.
#[inline]
fn guess(n: usize, t0: i64, t1: i64, key: i64) -> usize {
    if key <= t0 {
        0
    } else if key >= t1 {
        n - 1
    } else {
        let (d, span) = (key.wrapping_sub(t0) as u64, t1.wrapping_sub(t0) as u64);
        ((d as f64 / span as f64 * (n - 1) as f64) as usize).min(n - 1)
    }
}

/// [`partition_by_time`] over a slice, `time` giving each element's time.
#[inline]
pub fn partition_slice_by_time<T>(
    v: &[T],
    time: impl Fn(&T) -> i64,
    key: i64,
    pred: impl Fn(i64) -> bool,
) -> usize {
    partition_by_time(v.len(), |i| time(&v[i]), key, pred)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn picks_equal_the_branching_select_bit_for_bit() {
        let vals = [
            0.0,
            -0.0,
            1.5,
            -2.25,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -f64::NAN,
            f64::MIN_POSITIVE / 2.0,
            f64::MAX,
        ];
        for &a in &vals {
            for &b in &vals {
                for c in [false, true] {
                    let want = if c { a } else { b };
                    assert_eq!(pick_f64(c, a, b).to_bits(), want.to_bits(), "{c} {a} {b}");
                }
            }
        }
        for (a, b) in [(0, usize::MAX), (7, 3), (usize::MAX, 1)] {
            assert_eq!(pick_usize(true, a, b), a);
            assert_eq!(pick_usize(false, a, b), b);
        }
    }

    /// Equal to the binary search of `partition_point` on sorted times with repeats, gaps
    /// and clusters (where the guess is far off), for keys inside, on and outside the span.
    #[test]
    fn partition_by_time_equals_partition_point() {
        let mut rng = StdRng::seed_from_u64(11);
        let mut far = 0;
        for case in 0..3000 {
            let n = rng.random_range(0..60);
            let mut ts: Vec<i64> = (0..n)
                .map(|_| match case % 3 {
                    0 => rng.random_range(0..40) * 50_000,
                    1 => rng.random_range(0..4) * 1_000_000 + rng.random_range(0..5),
                    _ => rng.random_range(-3..3) * i64::MAX / 4,
                })
                .collect();
            ts.sort_unstable();
            for _ in 0..20 {
                let key = if !ts.is_empty() && rng.random_range(0..3) == 0 {
                    ts[rng.random_range(0..ts.len())]
                } else {
                    rng.random_range(-100_000..2_100_000) * [1, 2][case % 2]
                };
                let lt = ts.partition_point(|&x| x < key);
                let le = ts.partition_point(|&x| x <= key);
                assert_eq!(partition_slice_by_time(&ts, |&x| x, key, |x| x < key), lt);
                assert_eq!(partition_slice_by_time(&ts, |&x| x, key, |x| x <= key), le);
                if let (Some(&a), Some(&b)) = (ts.first(), ts.last()) {
                    far += usize::from(guess(n, a, b, key).abs_diff(lt) > WALK);
                }
            }
        }
        // The fallback search is exercised too.
        assert!(far > 100, "{far}");
    }
}
