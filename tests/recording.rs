//! Integration tests of the Rerun recordings (`sim_eval::output::recording`).
//!
//! They drive the real pipeline (expert replay on nuScenes mini `mini_val`, one 4 s episode
//! per scene) from the data root named by `NUSCENES_DATAROOT`, and panic when it is not set.
//! When the `rerun` CLI (rerun-sdk 0.36.3) is found on `PATH` or in `./.venv/bin`, the
//! recording is also checked with `rerun rrd verify` and `rerun rrd stats`.

mod common;
use common::dataroot;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use sim_eval::eval::RunContext;
use sim_eval::eval::run::run_scenario;
use sim_eval::output::recording::{
    RecordOptions, check_rrd_file, episode_root, expected_entity_paths, record_run,
    selected_episodes,
};
use sim_eval::output::report::RunOutput;

/// First bytes of every `.rrd` written by rerun 0.36 (`re_log_encoding::rrd::RRD_FOURCC`).
const RRD_MAGIC: &[u8; 4] = b"RRF2";

const SCENARIO: &str = r#"
description = "recording test: expert replay, one short episode per mini_val scene"
horizon_s = 4.0

[source]
version = "v1.0-mini"
split = "mini_val"
max_starts_per_scene = 1

[planner]
expert = true
"#;

/// The expert run, computed once for all tests.
fn run() -> &'static RunOutput {
    static RUN: OnceLock<RunOutput> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("rec-test.toml");
        std::fs::write(&path, SCENARIO).expect("write the scenario");
        let sc = sim_eval::eval::scenario::load(path.to_str().expect("UTF-8 temp path"))
            .expect("load the scenario");
        let ctx = RunContext {
            dataroot: dataroot(),
            cache_dir: dir.path().join("cache"),
            threads: 2,
            progress: false,
            python_env: None,
            shard: sim_eval::eval::shard::Shard::ALL,
        };
        run_scenario(&ctx, &sc).expect("run the expert scenario")
    })
}

fn dir_entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("list dir")
        .map(|e| {
            e.expect("dir entry")
                .file_name()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    v.sort();
    v
}

/// The rerun CLI: `rerun` on PATH, else `./.venv/bin/rerun`.
fn rerun_cli() -> Option<PathBuf> {
    let candidates = [
        PathBuf::from("rerun"),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/rerun"),
    ];
    candidates.into_iter().find(|c| {
        Command::new(c)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

#[test]
fn records_a_real_run_atomically() {
    let out = run();
    assert_eq!(out.traces.len(), 1, "one planner row (expert)");
    assert_eq!(
        out.traces[0].len(),
        2,
        "mini_val has two scenes, one start each"
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("nested").join("run.rrd");
    let n = record_run(
        &path,
        "sim_eval_test",
        out,
        &RecordOptions { max_episodes: 12 },
    )
    .expect("record");
    assert_eq!(n, 2);
    assert_eq!(
        check_rrd_file(&path).expect("a finished RRD file"),
        std::fs::metadata(&path).unwrap().len()
    );
    let bytes = std::fs::read(&path).expect("the recording exists");
    assert!(
        bytes.len() > 1000,
        "recording is only {} bytes",
        bytes.len()
    );
    assert_eq!(
        &bytes[..4],
        RRD_MAGIC,
        "not an RRD stream: starts with {:?}",
        &bytes[..4]
    );
    assert_eq!(
        dir_entries(path.parent().unwrap()),
        vec!["run.rrd".to_string()],
        "no temporary file remains"
    );

    // One planner row: episodes/<scene>/<t0>, t0 in seconds since the scene's first ego pose.
    let root = episode_root(out, 0, 0).unwrap();
    let tail = root
        .strip_prefix("episodes/scene-")
        .expect("episodes/<scene>/<t0>");
    let t0 = tail.split('/').nth(1).expect("t0 level");
    assert!(
        t0.starts_with('t') && t0[1..].parse::<f64>().is_ok(),
        "{root}"
    );
    let paths = expected_entity_paths(out, &RecordOptions { max_episodes: 12 }).unwrap();
    for e in [
        "attribution",
        "map/drivable_area",
        "log/path",
        "ego/box",
        "ego/trail",
        "plan/closed_loop",
        "agents",
        "metrics/d",
    ] {
        assert!(
            paths.contains(&format!("{root}/{e}")),
            "{root}/{e} missing from {paths:?}"
        );
    }

    if let Some(cli) = rerun_cli() {
        let verify = Command::new(&cli)
            .args(["rrd", "verify"])
            .arg(&path)
            .output()
            .expect("run rerun rrd verify");
        assert!(
            verify.status.success(),
            "rerun rrd verify failed:\n{}",
            String::from_utf8_lossy(&verify.stderr)
        );
        // `rerun rrd stats` lists entities one per line as `/<path>: <chunks>`.
        let stats = Command::new(&cli)
            .args(["rrd", "stats"])
            .arg(&path)
            .output()
            .expect("run rerun rrd stats");
        let text = String::from_utf8_lossy(&stats.stdout).into_owned();
        assert!(
            stats.status.success(),
            "rerun rrd stats failed:\n{}",
            String::from_utf8_lossy(&stats.stderr)
        );
        let listed: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix('/')?.split_once(": ").map(|(p, _)| p))
            .collect();
        for p in &paths {
            assert!(
                listed.contains(&p.as_str()),
                "rerun rrd stats does not list /{p}:\n{text}"
            );
        }
        let ours: Vec<&str> = listed
            .iter()
            .copied()
            .filter(|p| p.starts_with("episodes"))
            .collect();
        assert_eq!(
            ours.len(),
            paths.len(),
            "unexpected entities: {ours:?} vs {paths:?}"
        );
    } else {
        eprintln!(
            "note: no rerun CLI on PATH or in .venv/bin; skipped `rerun rrd verify` and `rerun rrd stats`"
        );
    }
}

#[test]
fn max_episodes_caps_the_recording() {
    let out = run();
    let opts = RecordOptions { max_episodes: 1 };
    assert_eq!(selected_episodes(out, &opts), vec![(0, 0)]);
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("one.rrd");
    assert_eq!(
        record_run(&path, "sim_eval_test", out, &opts).expect("record"),
        1
    );
    let paths = expected_entity_paths(out, &opts).unwrap();
    let root = episode_root(out, 0, 0).unwrap();
    assert_eq!(paths[0], "episodes");
    assert!(
        paths[1..]
            .iter()
            .all(|p| p.starts_with(&format!("{root}/"))),
        "{paths:?}"
    );

    let e = record_run(
        &dir.path().join("none.rrd"),
        "sim_eval_test",
        out,
        &RecordOptions { max_episodes: 0 },
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("max_episodes"), "{e:#}");
    assert_eq!(dir_entries(dir.path()), vec!["one.rrd".to_string()]);
}

#[test]
fn unwritable_path_errors_naming_it_and_leaves_nothing() {
    let out = run();
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("plain-file");
    std::fs::write(&file, b"not a directory").unwrap();
    let path = file.join("run.rrd");
    let e = record_run(
        &path,
        "sim_eval_test",
        out,
        &RecordOptions { max_episodes: 12 },
    )
    .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains(&path.display().to_string()),
        "error does not name {}: {msg}",
        path.display()
    );
    assert!(!path.exists());
    assert_eq!(
        dir_entries(dir.path()),
        vec!["plain-file".to_string()],
        "no partial or temporary file"
    );

    // A directory where the file should go: the rename fails, the temp file is cleaned up.
    let target = dir.path().join("taken.rrd");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), b"x").unwrap();
    let e = record_run(
        &target,
        "sim_eval_test",
        out,
        &RecordOptions { max_episodes: 12 },
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").contains(&target.display().to_string()),
        "{e:#}"
    );
    assert_eq!(
        dir_entries(dir.path()),
        vec!["plain-file".to_string(), "taken.rrd".to_string()],
        "no temporary file"
    );
    assert_eq!(dir_entries(&target), vec!["keep".to_string()]);
}

#[test]
fn several_planner_rows_get_a_planner_level_and_a_fair_share() {
    let out = run();
    let mut report = out.report.clone();
    let mut second = report.planners[0].clone();
    second.name = "delta ctrl".into();
    report.planners.push(second);
    let two = RunOutput {
        report,
        traces: vec![out.traces[0].clone(), out.traces[0].clone()],
        logs: out.logs.clone(),
        episode_logs: Vec::new(),
        metrics: vec![out.metrics[0].clone(), out.metrics[0].clone()],
        episode_scenes: out.episode_scenes.clone(),
    };
    let opts = RecordOptions { max_episodes: 3 };
    assert_eq!(selected_episodes(&two, &opts), vec![(0, 0), (0, 1), (1, 0)]);
    let r0 = episode_root(&two, 0, 0).unwrap();
    let r1 = episode_root(&two, 1, 0).unwrap();
    assert!(r0.starts_with("episodes/expert-log/scene-"), "{r0}");
    assert!(r1.starts_with("episodes/delta_ctrl/scene-"), "{r1}");
    assert_eq!(
        r0.strip_prefix("episodes/expert-log/"),
        r1.strip_prefix("episodes/delta_ctrl/")
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("two.rrd");
    assert_eq!(
        record_run(&path, "sim_eval_test", &two, &opts).expect("record"),
        3
    );
    check_rrd_file(&path).expect("a finished RRD file");
    let paths = expected_entity_paths(&two, &opts).unwrap();
    assert_eq!(
        paths.iter().filter(|p| p.ends_with("/ego/box")).count(),
        3,
        "{paths:?}"
    );
}

/// A learned planner trained inline (2 epochs, one hidden layer of 16) with `inputs`, driven
/// on one short episode per mini_val scene; 2-fold cross-validation over those two scenes
/// (each driven by a planner trained on the other), so that training reads the same logs,
/// with their maps, as the rollouts.
fn learned_scenario(inputs: &str) -> String {
    format!(
        r#"
description = "recording test: a tiny learned planner with scene inputs or without"
horizon_s = 2.0

[source]
version = "v1.0-mini"
split = "mini_val"
max_starts_per_scene = 1

[planner]
cv_folds = 2
baselines = false

[planner.train]
encoding = "relative"
inputs = {inputs}
epochs = 2
hidden = [16]
"#
    )
}

fn run_toml(name: &str, toml: &str) -> RunOutput {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join(format!("{name}.toml"));
    std::fs::write(&path, toml).expect("write the scenario");
    let sc = sim_eval::eval::scenario::load(path.to_str().expect("UTF-8 temp path"))
        .expect("load the scenario");
    let ctx = RunContext {
        dataroot: dataroot(),
        cache_dir: dir.path().join("cache"),
        threads: 2,
        progress: false,
        python_env: None,
        shard: sim_eval::eval::shard::Shard::ALL,
    };
    run_scenario(&ctx, &sc).expect("run the scenario")
}

const OBS_ENTITIES: [&str; 4] = [
    "obs/route",
    "obs/agents",
    "obs/agent_velocities",
    "obs/rays",
];

/// Record `out`; return the expected paths and, with the rerun CLI, the entity paths
/// `rerun rrd stats` lists.
fn record_and_list(out: &RunOutput) -> (Vec<String>, Option<Vec<String>>) {
    let opts = RecordOptions { max_episodes: 12 };
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("run.rrd");
    record_run(&path, "sim_eval_test", out, &opts).expect("record");
    check_rrd_file(&path).expect("a finished RRD file");
    let paths = expected_entity_paths(out, &opts).unwrap();
    let listed = rerun_cli().map(|cli| {
        let verify = Command::new(&cli)
            .args(["rrd", "verify"])
            .arg(&path)
            .output()
            .expect("run rerun rrd verify");
        assert!(
            verify.status.success(),
            "rerun rrd verify failed:\n{}",
            String::from_utf8_lossy(&verify.stderr)
        );
        let stats = Command::new(&cli)
            .args(["rrd", "stats"])
            .arg(&path)
            .output()
            .expect("run rerun rrd stats");
        assert!(stats.status.success());
        String::from_utf8_lossy(&stats.stdout)
            .lines()
            .filter_map(|l| {
                l.strip_prefix('/')?
                    .split_once(": ")
                    .map(|(p, _)| p.to_string())
            })
            .filter(|p| p.starts_with("episodes"))
            .collect()
    });
    (paths, listed)
}

#[test]
fn a_scene_aware_planner_records_what_it_saw_and_an_ego_only_one_does_not() {
    let aware = run_toml(
        "scene-aware",
        &learned_scenario(r#"["ego", "route", "agents", "drivable"]"#),
    );
    assert_eq!(aware.traces.len(), 1, "one planner row");
    assert_eq!(aware.traces[0].len(), 2, "one start per mini_val scene");
    let (paths, listed) = record_and_list(&aware);
    for i in 0..aware.traces[0].len() {
        let root = episode_root(&aware, 0, i).unwrap();
        for e in OBS_ENTITIES {
            let p = format!("{root}/{e}");
            assert!(paths.contains(&p), "{p} missing from {paths:?}");
            if let Some(l) = &listed {
                assert!(l.contains(&p), "rerun rrd stats does not list /{p}: {l:?}");
            }
        }
    }
    if let Some(l) = &listed {
        assert_eq!(l.len(), paths.len(), "{l:?} vs {paths:?}");
    }
    // What the planner saw is in the trace, and it is what gets drawn: every replan holds
    // all three scene groups.
    for tr in &aware.traces[0] {
        assert!(!tr.replans.is_empty());
        for p in &tr.replans {
            let obs = p.obs.as_ref().expect("the rollout keeps the observation");
            assert!(obs.scene.route.is_some() && obs.scene.agents.is_some());
            assert!(obs.scene.rays.is_some());
        }
    }

    let ego = run_toml("ego-only", &learned_scenario(r#"["ego"]"#));
    let (paths, listed) = record_and_list(&ego);
    assert!(
        paths.iter().all(|p| !p.contains("/obs/")),
        "an ego-only planner's recording has obs entities: {paths:?}"
    );
    assert!(paths.iter().any(|p| p.ends_with("/plan/closed_loop")));
    if let Some(l) = &listed {
        assert!(l.iter().all(|p| !p.contains("/obs/")), "{l:?}");
        assert_eq!(l.len(), paths.len(), "{l:?} vs {paths:?}");
    }
}
