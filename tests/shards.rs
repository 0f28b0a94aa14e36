//! Scale-out on the real mini data: the same report bytes for any thread count and any
//! sharding (`--shard k/N` + `merge`), shards that train only their share, and merges that
//! refuse anything but one complete set of one run.

mod common;
use common::{ctx, write_scenario};

use sim_eval::eval::RunContext;
use sim_eval::eval::run::{Collected, collect, finish, run_scenario};
use sim_eval::eval::scenario::{self, LoadedScenario};
use sim_eval::eval::shard::{Shard, read_set};

/// Cross-validated learned rows (2 encodings × 2 seeds × 2 folds), the baselines and the
/// expert, on both mini_val scenes, perturbed on both sides: every kind of batch.
const BODY: &str = r#"description = "shards"
horizon_s = 4.0
[source]
split = "mini_val"
max_starts_per_scene = 3
[planner]
seeds = [0, 1]
encodings = ["relative", "delta"]
cv_folds = 2
expert = true
[planner.train]
epochs = 4
hidden = [16]
[perturbation]
lateral_m = 0.5
"#;

fn scenario(dir: &std::path::Path, name: &str, body: &str) -> LoadedScenario {
    scenario::load(&write_scenario(dir, name, body)).unwrap()
}

fn report_bytes(out: &sim_eval::output::report::RunOutput) -> Vec<u8> {
    serde_json::to_vec_pretty(&out.report).unwrap()
}

/// Shard `k/n` of `sc` as its file holds it (serialised and read back).
fn shard_file(
    base: &RunContext,
    sc: &LoadedScenario,
    k: usize,
    n: usize,
    dir: &std::path::Path,
) -> std::path::PathBuf {
    let c = RunContext {
        shard: Shard { index: k, count: n },
        ..base.clone()
    };
    let part = collect(&c, sc).unwrap();
    let path = sim_eval::eval::shard::shard_path(dir, &sc.name, c.shard);
    sim_eval::util::io::write_json(&path, &part).unwrap();
    path
}

fn merged(paths: &[std::path::PathBuf]) -> anyhow::Result<sim_eval::output::report::RunOutput> {
    let parts: Vec<Collected> = read_set(paths, |c: &Collected| &c.header)?;
    finish(parts)
}

#[test]
fn any_thread_count_and_any_sharding_give_the_same_report_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), "shards", BODY);
    let mut want = None;
    for threads in [1, 2, 3] {
        let c = RunContext {
            threads,
            ..ctx(cache.path())
        };
        let bytes = report_bytes(&run_scenario(&c, &sc).unwrap());
        match &want {
            None => want = Some(bytes),
            Some(w) => assert!(*w == bytes, "{threads} threads changed the report"),
        }
    }
    let want = want.unwrap();
    for n in [1, 2, 3] {
        let sdir = tempfile::tempdir().unwrap();
        let paths: Vec<_> = (1..=n)
            .map(|k| shard_file(&ctx(cache.path()), &sc, k, n, sdir.path()))
            .collect();
        let out = merged(&paths).unwrap();
        assert!(
            report_bytes(&out) == want,
            "{n} shards merged differ from the unsharded run"
        );
    }
}

#[test]
fn a_shard_trains_only_its_share_of_the_planners() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), "share", BODY);
    // 2 encodings × 2 seeds × 2 folds = 8 training jobs: shard 1/3 owns jobs 0, 3 and 6.
    let cache = tempfile::tempdir().unwrap();
    let c = RunContext {
        shard: Shard { index: 1, count: 3 },
        ..ctx(cache.path())
    };
    let part = collect(&c, &sc).unwrap();
    assert_eq!(std::fs::read_dir(cache.path()).unwrap().count(), 3);
    let trained: usize = part.amounts.iter().map(Vec::len).sum();
    assert_eq!(trained, 3);
    assert!(part.results.len() < part.batches);
}

#[test]
fn merge_refuses_mixed_missing_and_doubled_shards() {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let sdir = tempfile::tempdir().unwrap();
    let a = scenario(dir.path(), "a", BODY);
    let base = ctx(cache.path());
    let a1 = shard_file(&base, &a, 1, 2, sdir.path());
    let a2 = shard_file(&base, &a, 2, 2, sdir.path());
    let err = |paths: &[std::path::PathBuf]| match merged(paths) {
        Ok(_) => panic!("merged {paths:?}"),
        Err(e) => format!("{e:#}"),
    };
    // Missing: a partial merge would look complete.
    assert!(err(&[a1.clone()]).contains("shard(s) 2/2 of a are missing"));
    // Twice.
    let copy = sdir.path().join("copy.json");
    std::fs::copy(&a1, &copy).unwrap();
    assert!(err(&[a1.clone(), copy, a2.clone()]).contains("are both shard 1/2"));
    // Another scenario, and the same name from another scenario file.
    let b = scenario(
        dir.path(),
        "b",
        &BODY.replace("lateral_m = 0.5", "lateral_m = 0.7"),
    );
    let bdir = tempfile::tempdir().unwrap();
    let b2 = shard_file(&base, &b, 2, 2, bdir.path());
    assert!(err(&[a1.clone(), b2]).contains("different scenarios (a vs b)"));
    let a_other = scenario(
        bdir.path(),
        "a",
        &BODY.replace("lateral_m = 0.5", "lateral_m = 0.7"),
    );
    let other2 = shard_file(&base, &a_other, 2, 2, bdir.path());
    assert!(err(&[a1.clone(), other2]).contains("different scenario files"));
    // Another shard count.
    let c3 = shard_file(&base, &a, 2, 3, bdir.path());
    assert!(err(&[a1.clone(), c3]).contains("different shard counts (2 vs 3)"));
    // Not a shard file at all.
    let junk = sdir.path().join("junk.json");
    std::fs::write(&junk, "{\"format\": \"sim-eval-run-v3\"}").unwrap();
    assert!(err(&[junk]).contains("not a sim-eval-shard-v1 shard file"));
    // The complete set merges.
    assert!(merged(&[a2, a1]).is_ok());
}

#[test]
fn shard_arguments_are_checked() {
    for bad in ["3/2", "0/0", "a/b"] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_sim-eval"))
            .args(["run", "expert-replay", "--shard", bad])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad}");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains("--shard"), "{bad}: {e}");
    }
}

#[test]
fn a_sharded_comparison_merges_into_the_same_report() {
    use sim_eval::eval::compare::{
        CompareCollected, CompareOptions, collect_compare, finish_compare, run_compare,
    };
    use sim_eval::learn::train::TrainSpec;
    use sim_eval::planner::encoding::{Encoding, Loss};
    let root = common::dataroot();
    let train = sim_eval::eval::train::load_split(&root, "v1.0-mini", "train").unwrap();
    let val = sim_eval::eval::train::load_split(&root, "v1.0-mini", "val").unwrap();
    let opts = CompareOptions {
        base: TrainSpec {
            epochs: 2,
            hidden: vec![8],
            ..TrainSpec::default()
        },
        inputs: vec![sim_eval::observation::InputSet::ego()],
        encodings: vec![Encoding::Relative, Encoding::Delta],
        losses: vec![Loss::L1],
        seeds: vec![0, 1],
        replicate_seeds: vec![2],
        cv_folds: 2,
        threads: 2,
        data_label: "mini".into(),
        version: "v1.0-mini".into(),
        command: "sim-eval compare".into(),
        shard: Shard::ALL,
    };
    let want = serde_json::to_vec(&run_compare(&opts, &train, &val).unwrap()).unwrap();
    for n in [2, 3] {
        let parts: Vec<CompareCollected> = (1..=n)
            .map(|k| {
                let o = CompareOptions {
                    shard: Shard { index: k, count: n },
                    threads: 1 + k % 2,
                    ..opts.clone()
                };
                let part = collect_compare(&o, &train, &val).unwrap();
                serde_json::from_slice(&serde_json::to_vec(&part).unwrap()).unwrap()
            })
            .collect();
        let got = serde_json::to_vec(&finish_compare(parts).unwrap()).unwrap();
        assert!(got == want, "{n} compare shards merged differ");
    }
}

#[test]
fn a_report_with_replications_reads_back_as_written() {
    // Every field once: a replication's seed list and its test's seed count once collided
    // under one JSON key.
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let body = BODY.replace(
        "seeds = [0, 1]\n",
        "seeds = [0, 1]\nreplicate_seeds = [2, 3]\n",
    );
    let sc = scenario(dir.path(), "rep", &body);
    let out = run_scenario(&ctx(cache.path()), &sc).unwrap();
    assert!(out.report.paired.iter().any(|p| p.replication.is_some()));
    let bytes = report_bytes(&out);
    let back: sim_eval::output::report::RunReport = serde_json::from_slice(&bytes).unwrap();
    assert!(serde_json::to_vec_pretty(&back).unwrap() == bytes);
}
