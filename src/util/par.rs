//! The crate's one parallel map, on rayon: every parallel section (planner training, folds,
//! episode batches, DAgger rollouts, compare's fits) runs on the thread pool of the command
//! (`--threads N`, [`with_threads`]), and results come back in input order, so no number
//! depends on the thread count or the schedule (tested with 1, 2 and 3 threads).

use anyhow::{Context, Result};
use rayon::prelude::*;

/// `f` over `items` on the current pool; results in input order; the first error (in input
/// order) wins.
pub fn map<I, T, F>(items: I, f: F) -> Result<Vec<T>>
where
    I: IntoParallelIterator,
    I::Iter: IndexedParallelIterator,
    T: Send,
    F: Fn(I::Item) -> Result<T> + Sync + Send,
{
    let out: Vec<Result<T>> = items.into_par_iter().map(f).collect();
    out.into_iter().collect()
}

/// Run `f` on a pool of `threads` threads (the current one when it has that many already, so
/// nested entry points share it).
pub fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
    let threads = threads.max(1);
    if rayon::current_thread_index().is_some() && rayon::current_num_threads() == threads {
        return f();
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .with_context(|| format!("cannot start {threads} worker threads"))?
        .install(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_order_for_any_thread_count() {
        for threads in [1, 2, 3] {
            let v = with_threads(threads, || map(0..100usize, |i| Ok(i * i))).unwrap();
            assert_eq!(v, (0..100).map(|i| i * i).collect::<Vec<_>>());
            let nested = with_threads(threads, || {
                map(0..4usize, |i| {
                    with_threads(threads, || Ok(rayon::current_num_threads() + i))
                })
            })
            .unwrap();
            assert_eq!(nested, (0..4).map(|i| threads + i).collect::<Vec<_>>());
        }
        let e = with_threads(2, || {
            map(0..10usize, |i| {
                if i >= 3 {
                    anyhow::bail!("job {i}")
                } else {
                    Ok(i)
                }
            })
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "job 3");
    }
}
