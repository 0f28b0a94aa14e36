//! Integration tests of `sim-eval check` through the library: baselines are recorded from
//! small temporary scenarios (mini_val, 2 starts per scene, 4 s horizon) into temporary
//! folders, then edited or re-checked.
//!
//! The nuScenes mini tables are read from the folder named by `NUSCENES_DATAROOT` (the
//! folder holding `v1.0-mini/` and `maps/`); the tests panic when it is not set.

mod common;
use common::dataroot;

use std::path::PathBuf;

use serde_json::Value;
use sim_eval::eval::RunContext;
use sim_eval::eval::check::{
    BASELINE_FORMAT, CheckOptions, CheckOutcome, MetricCheck, Status, baseline_path, render_json,
    render_markdown_summary, render_table, run_check,
};
use sim_eval::eval::scenario;
use tempfile::TempDir;

/// Expert replay: no training, fast.
const EXPERT: &str = r#"description = "check test: expert replay"
horizon_s = 4.0

[source]
split = "mini_val"
max_starts_per_scene = 2

[planner]
expert = true
"#;

/// A learned planner from a small inline spec trained on mini_train.
fn learned(epochs: usize) -> String {
    format!(
        r#"description = "check test: learned planner"
horizon_s = 4.0

[source]
split = "mini_val"
max_starts_per_scene = 2

[planner]
train_split = "mini_train"
# One row per scenario keeps these tests' row counts simple.
baselines = false

[planner.train]
encoding = "relative"
epochs = {epochs}
hidden = [64, 64]
"#
    )
}

/// A temporary workspace: scenario files, a baselines folder and a planner cache.
struct Ws {
    dir: TempDir,
}

impl Ws {
    fn new() -> Ws {
        Ws {
            dir: tempfile::tempdir().expect("tempdir"),
        }
    }
    fn ctx(&self) -> RunContext {
        self.ctx_with_cache("cache")
    }
    fn ctx_with_cache(&self, cache: &str) -> RunContext {
        RunContext {
            dataroot: dataroot(),
            cache_dir: self.dir.path().join(cache),
            threads: 2,
            progress: false,
            python_env: None,
            shard: sim_eval::eval::shard::Shard::ALL,
        }
    }
    /// A context whose data root does not exist: any attempt to run a scenario fails, so a
    /// check that errors cleanly with it proved its point before running anything.
    fn no_data_ctx(&self) -> RunContext {
        RunContext {
            dataroot: self.dir.path().join("no-such-dataroot"),
            cache_dir: self.dir.path().join("cache"),
            threads: 2,
            progress: false,
            python_env: None,
            shard: sim_eval::eval::shard::Shard::ALL,
        }
    }
    fn baselines(&self) -> PathBuf {
        self.dir.path().join("baselines")
    }
    /// Write `NAME.toml`; returns the path argument `check` takes.
    fn scenario(&self, name: &str, text: &str) -> String {
        let p = self.dir.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).expect("write scenario");
        p.to_string_lossy().into_owned()
    }
    fn opts(&self, scenario: &str, update: bool) -> CheckOptions {
        CheckOptions {
            scenarios: vec![scenario.to_string()],
            all: false,
            update,
            baselines_dir: self.baselines(),
            ..Default::default()
        }
    }
    fn baseline_file(&self, name: &str) -> PathBuf {
        baseline_path(&self.baselines(), name)
    }
    fn read_json(&self, name: &str) -> Value {
        let p = self.baseline_file(name);
        serde_json::from_str(
            &std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
        )
        .expect("baseline JSON")
    }
    fn write_json(&self, name: &str, v: &Value) {
        std::fs::write(
            self.baseline_file(name),
            serde_json::to_string_pretty(v).unwrap(),
        )
        .expect("write baseline");
    }
    /// `update`, asserting it wrote the baseline.
    fn record(&self, scenario: &str) -> CheckOutcome {
        let o = run_check(&self.ctx(), &self.opts(scenario, true)).expect("update");
        assert!(!o.failed);
        assert_eq!(o.updated.len(), 1, "{o:?}");
        o
    }
}

/// Multiply one metric of every planner row of a baseline.
fn scale_metric(v: &mut Value, metric: &str, factor: f64) {
    for (_, p) in v["planners"].as_object_mut().expect("planners object") {
        let x = p["metrics"][metric].as_f64().expect("metric value");
        p["metrics"][metric] = (x * factor).into();
    }
}

fn rows<'a>(o: &'a CheckOutcome, metric: &str) -> Vec<&'a MetricCheck> {
    o.rows.iter().filter(|r| r.metric == metric).collect()
}

fn err_text(r: anyhow::Result<CheckOutcome>) -> String {
    match r {
        Ok(o) => panic!("expected an error, got\n{}", render_table(&o)),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn planted_regression_fails_and_names_the_metric() {
    let ws = Ws::new();
    let sc = ws.scenario("planted", &learned(60));
    ws.record(&sc);
    // The baseline now claims a planner three times better than the real one.
    let mut v = ws.read_json("planted");
    scale_metric(&mut v, "d_mean", 1.0 / 3.0);
    scale_metric(&mut v, "d_final", 1.0 / 3.0);
    ws.write_json("planted", &v);

    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).expect("check runs");
    let table = render_table(&o);
    assert!(o.failed, "{table}");
    for m in ["d_mean", "d_final"] {
        let r = rows(&o, m);
        assert_eq!(r.len(), 1, "{table}");
        assert_eq!(r[0].status, Status::Fail, "{table}");
        assert_eq!(r[0].planner, "relative");
        assert!(
            r[0].change > 0.0 && (r[0].change - (r[0].now - r[0].baseline)).abs() == 0.0,
            "{table}"
        );
        assert_eq!(r[0].tolerance, "rel 5%");
    }
    // Untouched metrics still pass exactly.
    for m in ["time_to_divergence_s", "collision_rate", "episodes"] {
        assert!(
            rows(&o, m)
                .iter()
                .all(|r| r.status == Status::Pass && r.change == 0.0),
            "{m}: {table}"
        );
    }
    assert!(
        table.contains("d_mean") && table.contains("FAIL") && table.contains("check FAILED"),
        "{table}"
    );
    let line = table
        .lines()
        .find(|l| l.contains("d_mean"))
        .expect("a d_mean line");
    assert!(line.contains("FAIL") && line.contains("relative"), "{line}");

    let j: Value = serde_json::from_str(&render_json(&o)).expect("render_json is JSON");
    assert_eq!(j["failed"], true);
    assert!(
        j["rows"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["metric"] == "d_mean" && r["status"] == "FAIL"),
        "{j}"
    );
    let md = render_markdown_summary(&o);
    assert!(
        md.contains("failed") && md.contains("### Failures") && md.contains("`d_mean`"),
        "{md}"
    );
}

#[test]
fn degraded_controller_fails_on_drift() {
    // A change to the closed loop (here the tracking controller, standing in for a code change
    // in the simulator) that makes drift worse while the scenario's intent stays the same.
    let ws = Ws::new();
    let sc = ws.scenario("loop", EXPERT);
    ws.record(&sc);
    let degraded = format!(
        "{EXPERT}\n[controller]\nlookahead_min = 12.0\nlookahead_gain = 1.5\nlookahead_max = 30.0\nspeed_kp = 0.05\n"
    );
    std::fs::write(&sc, &degraded).unwrap();
    // Point the baseline at the edited file, as if the behaviour had changed under an
    // unchanged scenario.
    let mut v = ws.read_json("loop");
    v["scenario_hash"] = scenario::load(&sc).unwrap().hash.into();
    ws.write_json("loop", &v);

    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).expect("check runs");
    let table = render_table(&o);
    assert!(o.failed, "{table}");
    let d = rows(&o, "d_mean");
    assert_eq!(d.len(), 1, "{table}");
    assert_eq!(d[0].planner, "expert-log");
    assert_eq!(d[0].status, Status::Fail, "{table}");
    assert!(d[0].now > d[0].baseline, "{table}");
    assert_eq!(rows(&o, "d_final")[0].status, Status::Fail, "{table}");
    // Nothing can have improved by degrading the controller.
    assert!(
        o.rows.iter().all(|r| r.status != Status::Improved),
        "{table}"
    );
}

#[test]
fn improvement_passes_with_refresh_hint() {
    let ws = Ws::new();
    let sc = ws.scenario("better", &learned(20));
    ws.record(&sc);
    // The baseline claims a worse planner than the real one.
    let mut v = ws.read_json("better");
    scale_metric(&mut v, "d_mean", 3.0);
    ws.write_json("better", &v);

    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).expect("check runs");
    let table = render_table(&o);
    assert!(!o.failed, "{table}");
    let d = rows(&o, "d_mean");
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].status, Status::Improved, "{table}");
    assert!(d[0].change < 0.0);
    assert!(o.rows.iter().all(|r| r.status != Status::Fail), "{table}");
    assert!(
        table.contains("IMPROVED") && table.contains(&format!("sim-eval check --update {sc}")),
        "{table}"
    );
    assert!(table.contains("check passed"), "{table}");
}

#[test]
fn higher_time_to_divergence_is_an_improvement_lower_a_failure() {
    let ws = Ws::new();
    let sc = ws.scenario("ttd", &learned(20));
    ws.record(&sc);
    let v0 = ws.read_json("ttd");

    // Baseline claims a shorter time to divergence: now is better.
    let mut v = v0.clone();
    scale_metric(&mut v, "time_to_divergence_s", 0.5);
    ws.write_json("ttd", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert!(!o.failed, "{}", render_table(&o));
    assert_eq!(
        rows(&o, "time_to_divergence_s")[0].status,
        Status::Improved,
        "{}",
        render_table(&o)
    );

    // Baseline claims a longer one: now is worse.
    let mut v = v0.clone();
    scale_metric(&mut v, "time_to_divergence_s", 2.0);
    ws.write_json("ttd", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert!(o.failed, "{}", render_table(&o));
    assert_eq!(
        rows(&o, "time_to_divergence_s")[0].status,
        Status::Fail,
        "{}",
        render_table(&o)
    );

    // A collision rate recorded lower than now by more than rate_abs fails; within it passes.
    let mut v = v0.clone();
    for (_, p) in v["planners"].as_object_mut().unwrap() {
        let c = p["metrics"]["collision_rate"].as_f64().unwrap();
        p["metrics"]["collision_rate"] = (c - 0.5).into(); // may go negative: only the difference matters
    }
    ws.write_json("ttd", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert_eq!(
        rows(&o, "collision_rate")[0].status,
        Status::Fail,
        "{}",
        render_table(&o)
    );
    assert_eq!(rows(&o, "collision_rate")[0].tolerance, "abs 0.02");
    let mut v = v0;
    for (_, p) in v["planners"].as_object_mut().unwrap() {
        let c = p["metrics"]["collision_rate"].as_f64().unwrap();
        p["metrics"]["collision_rate"] = (c - 0.01).into();
    }
    ws.write_json("ttd", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert_eq!(
        rows(&o, "collision_rate")[0].status,
        Status::Pass,
        "{}",
        render_table(&o)
    );
}

#[test]
fn edited_scenario_without_updated_baseline_is_caught_before_running() {
    let ws = Ws::new();
    let sc = ws.scenario("edited", EXPERT);
    ws.record(&sc);

    // A comment is an edit too: the hash covers the file's bytes.
    std::fs::write(&sc, format!("{EXPERT}# tweak\n")).unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(
        e.contains("scenario edited was edited since its baseline was recorded"),
        "{e}"
    );
    assert!(e.contains(&format!("sim-eval check --update {sc}")), "{e}");
    assert!(
        e.contains(&ws.baseline_file("edited").display().to_string()),
        "{e}"
    );
    assert!(
        !e.contains("no-such-dataroot"),
        "ran the scenario before checking the hash: {e}"
    );

    std::fs::write(&sc, EXPERT.replace("horizon_s = 4.0", "horizon_s = 5.0")).unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(
        e.contains("was edited since its baseline was recorded"),
        "{e}"
    );

    // Restoring the file makes the baseline valid again.
    std::fs::write(&sc, EXPERT).unwrap();
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert!(!o.failed, "{}", render_table(&o));
}

#[test]
fn missing_malformed_and_foreign_baselines_give_clear_errors() {
    let ws = Ws::new();
    let sc = ws.scenario("broken", EXPERT);
    let file = ws.baseline_file("broken").display().to_string();

    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(
        e.contains(&file) && e.contains(&format!("sim-eval check --update {sc}")),
        "{e}"
    );
    assert!(!e.contains("no-such-dataroot"), "{e}");

    ws.record(&sc);
    let good = std::fs::read_to_string(ws.baseline_file("broken")).unwrap();

    // Truncated JSON: file, line and column.
    let cut = &good[..good.len() / 2];
    std::fs::write(ws.baseline_file("broken"), cut).unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    let lines = cut.lines().count();
    assert!(
        e.contains(&format!("{file}:{lines}:")) && e.contains("malformed"),
        "{e}"
    );

    // Another schema version.
    std::fs::write(
        ws.baseline_file("broken"),
        good.replace(BASELINE_FORMAT, "sim-eval-baseline-v1"),
    )
    .unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(
        e.contains(&file) && e.contains("sim-eval-baseline-v1") && e.contains(BASELINE_FORMAT),
        "{e}"
    );

    // Right format, wrong fields.
    std::fs::write(
        ws.baseline_file("broken"),
        good.replace("\"d_final\"", "\"d_finale\""),
    )
    .unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(
        e.contains(&format!("{file}:")) && e.contains("d_finale"),
        "{e}"
    );

    // Hand-loosened tolerances are refused.
    let mut v: Value = serde_json::from_str(&good).unwrap();
    v["tolerances"]["drift_rel"] = 0.5.into();
    ws.write_json("broken", &v);
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(e.contains(&file) && e.contains("tolerances"), "{e}");

    // `update` replaces an unreadable baseline and says so.
    std::fs::write(ws.baseline_file("broken"), cut).unwrap();
    let o = run_check(&ws.ctx(), &ws.opts(&sc, true)).unwrap();
    assert!(
        o.notes
            .iter()
            .any(|n| n.contains("replacing unreadable baseline")),
        "{:?}",
        o.notes
    );
    assert_eq!(
        std::fs::read_to_string(ws.baseline_file("broken")).unwrap(),
        good
    );
}

#[test]
fn changed_planner_rows_and_episode_counts_fail() {
    let ws = Ws::new();
    let sc = ws.scenario("rows", EXPERT);
    ws.record(&sc);
    let v0 = ws.read_json("rows");

    let mut v = v0.clone();
    let row = v["planners"]["expert-log"].clone();
    v["planners"]["ghost"] = row;
    v["planners"]["expert-log"]["episodes"] = 99.into();
    ws.write_json("rows", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    let table = render_table(&o);
    assert!(o.failed, "{table}");
    let ghost: Vec<_> = o.rows.iter().filter(|r| r.planner == "ghost").collect();
    assert_eq!(ghost.len(), 1, "{table}");
    assert_eq!(
        (ghost[0].metric.as_str(), ghost[0].status),
        ("row", Status::Fail)
    );
    let ep = rows(&o, "episodes");
    assert_eq!(ep.len(), 1);
    assert_eq!(
        (ep[0].baseline, ep[0].status),
        (99.0, Status::Fail),
        "{table}"
    );
    assert!(
        table.contains("\"ghost\"") && table.contains("99"),
        "{table}"
    );

    // A row the baseline does not know fails too.
    let mut v = v0;
    let row = v["planners"]["expert-log"].clone();
    v["planners"] = serde_json::json!({ "someone-else": row });
    ws.write_json("rows", &v);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap();
    assert!(o.failed);
    assert!(
        o.rows
            .iter()
            .any(|r| r.planner == "expert-log" && r.metric == "row" && r.status == Status::Fail),
        "{}",
        render_table(&o)
    );
}

#[test]
fn update_writes_atomically_and_recheck_is_exactly_unchanged() {
    let ws = Ws::new();
    let sc = ws.scenario("stable", &learned(20));
    let o = ws.record(&sc);
    let path = ws.baseline_file("stable");
    assert_eq!(o.updated, vec![path.clone()]);
    assert!(
        o.notes.iter().any(|n| n.contains("new baseline")),
        "{:?}",
        o.notes
    );
    assert!(o.rows.iter().all(|r| r.status == Status::Updated));
    assert!(!rows(&o, "d_mean").is_empty());
    // Only the baseline itself is left in the folder: no temporary files.
    let names: Vec<String> = std::fs::read_dir(ws.baselines())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["stable.json".to_string()]);
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(
        text.ends_with("}\n") && text.contains("\n  \"scenario_hash\": "),
        "pretty JSON: {text}"
    );
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["format"], BASELINE_FORMAT);
    assert_eq!(v["scenario"], "stable");
    assert_eq!(
        v["scenario_hash"],
        scenario::load(&sc).unwrap().hash.as_str()
    );
    assert_eq!(v["tolerances"]["drift_rel"], 0.05);
    assert_eq!(v["tolerances"]["rate_abs"], 0.02);
    let p = &v["planners"]["relative"];
    assert!(p["episodes"].as_u64().unwrap() > 0);
    for m in [
        "d_mean",
        "d_final",
        "time_to_divergence_s",
        "collision_rate",
        "offroad_rate",
        "stall_rate",
    ] {
        let v = &p["metrics"][m];
        assert!(v.is_f64() || v.is_u64(), "{m}: {p}");
    }

    // Same machine, retrained from scratch in a fresh cache: identical numbers.
    let o = run_check(&ws.ctx_with_cache("cache-2"), &ws.opts(&sc, false)).unwrap();
    let table = render_table(&o);
    assert!(!o.failed, "{table}");
    assert!(o.rows.len() >= 6, "{table}");
    for r in &o.rows {
        assert_eq!(r.status, Status::Pass, "{table}");
        assert_eq!(r.change, 0.0, "{}: {table}", r.metric);
        assert_eq!(
            r.baseline.to_bits(),
            r.now.to_bits(),
            "{}: {table}",
            r.metric
        );
    }

    // Updating again changes nothing and writes nothing.
    let o = run_check(&ws.ctx(), &ws.opts(&sc, true)).unwrap();
    assert!(o.updated.is_empty(), "{o:?}");
    assert!(
        o.notes.iter().any(|n| n.contains("unchanged")),
        "{:?}",
        o.notes
    );
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text);

    // After a real change, update reports old → new.
    let mut v2 = v.clone();
    scale_metric(&mut v2, "d_mean", 2.0);
    ws.write_json("stable", &v2);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, true)).unwrap();
    assert_eq!(o.updated, vec![path.clone()]);
    assert!(
        o.notes
            .iter()
            .any(|n| n.contains("relative d_mean") && n.contains('→')),
        "{:?}",
        o.notes
    );
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
}

#[test]
fn all_checks_every_shipped_scenario_baseline_first() {
    // `--all` reads scenarios/ (the working directory is the crate root); with an empty
    // baselines folder it must stop before running anything and say how to record them.
    let ws = Ws::new();
    let opts = CheckOptions {
        scenarios: vec![],
        all: true,
        update: false,
        baselines_dir: ws.baselines(),
        ..Default::default()
    };
    let e = err_text(run_check(&ws.no_data_ctx(), &opts));
    let first = &scenario::list().unwrap()[0].0;
    assert!(
        e.contains(&format!("sim-eval check --update {first}")),
        "{e}"
    );
    assert!(!e.contains("no-such-dataroot"), "{e}");

    let none = CheckOptions {
        scenarios: vec![],
        all: false,
        update: false,
        baselines_dir: ws.baselines(),
        ..Default::default()
    };
    let e = err_text(run_check(&ws.no_data_ctx(), &none));
    assert!(e.contains("--all"), "{e}");
}

#[test]
fn processes_sharing_a_queue_check_every_scenario_once_in_list_order() {
    use sim_eval::eval::check::{merge_check, run_check_shard};
    use sim_eval::eval::shard::Shard;
    let ws = Ws::new();
    let a = ws.scenario("queue-a", EXPERT);
    let b = ws.scenario("queue-b", &learned(3));
    let c = ws.scenario(
        "queue-c",
        &EXPERT.replace("max_starts_per_scene = 2", "max_starts_per_scene = 1"),
    );
    let list = vec![a, b, c];
    let base = CheckOptions {
        scenarios: list.clone(),
        baselines_dir: ws.baselines(),
        ..Default::default()
    };
    run_check(
        &ws.ctx(),
        &CheckOptions {
            update: true,
            ..base.clone()
        },
    )
    .unwrap();
    let want = run_check(&ws.ctx(), &base).unwrap();
    assert!(!want.failed);
    // Two processes, one after the other: the first claims every scenario, the second none;
    // then three taking turns is the same as any interleaving. Either way the merge is the
    // unsharded outcome.
    for n in [2usize, 3] {
        let queue = ws.dir.path().join(format!("queue-{n}"));
        std::fs::create_dir_all(&queue).unwrap();
        let shards: Vec<_> = (1..=n)
            .map(|k| {
                run_check_shard(
                    &ws.ctx(),
                    &CheckOptions {
                        shard: Shard { index: k, count: n },
                        queue: Some(queue.clone()),
                        ..base.clone()
                    },
                )
                .unwrap()
            })
            .collect();
        assert_eq!(
            shards[0].rows.len(),
            want.rows.len(),
            "the first process takes all"
        );
        assert!(shards[1..].iter().all(|s| s.rows.is_empty()));
        let got = merge_check(shards).unwrap();
        assert_eq!(render_json(&got), render_json(&want), "{n} processes");
        assert_eq!(std::fs::read_dir(&queue).unwrap().count(), list.len());
    }
    // A claim another process holds is skipped.
    let queue = ws.dir.path().join("queue-held");
    std::fs::create_dir_all(&queue).unwrap();
    std::fs::write(queue.join("claim-1"), "").unwrap();
    let part = run_check_shard(
        &ws.ctx(),
        &CheckOptions {
            shard: Shard { index: 1, count: 2 },
            queue: Some(queue),
            ..base.clone()
        },
    )
    .unwrap();
    assert!(part.rows.iter().all(|r| r.0 != 1) && part.rows.iter().any(|r| r.0 == 0));
}

#[test]
fn the_queue_takes_the_most_expensive_scenario_first() {
    use sim_eval::eval::planners::work_estimate;
    let ws = Ws::new();
    let load = |name: &str, text: &str| scenario::load(&ws.scenario(name, text)).unwrap();
    let expert = work_estimate(&load("cost-expert", EXPERT));
    let bc = work_estimate(&load("cost-bc", &learned(100)));
    let longer = work_estimate(&load("cost-bc-long", &learned(400)));
    let dagger = work_estimate(&load(
        "cost-dagger",
        &learned(100).replace(
            "epochs = 100",
            "epochs = 100\nmode = \"dagger\"\ndagger_iterations = 4",
        ),
    ));
    assert!(
        expert < bc && bc < longer && bc < dagger,
        "{expert} {bc} {longer} {dagger}"
    );
}

#[test]
fn check_gates_the_first_two_seeds_and_refuses_a_baseline_of_other_seeds() {
    use sim_eval::eval::check::CHECK_SEEDS;
    let ws = Ws::new();
    let text = learned(2).replace(
        "baselines = false\n",
        "baselines = false\nseeds = [4, 7, 9]\n",
    );
    let sc = ws.scenario("three-seeds", &text);
    let o = run_check(&ws.ctx(), &ws.opts(&sc, true)).unwrap();
    assert!(!o.failed);
    let path = ws.baseline_file("three-seeds");
    let b: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(CHECK_SEEDS, 2);
    assert_eq!(b["seeds"], serde_json::json!([4, 7]), "{b}");
    assert!(!run_check(&ws.ctx(), &ws.opts(&sc, false)).unwrap().failed);
    // The same baseline, edited to claim other seeds, is refused before anything runs.
    let edited = std::fs::read_to_string(&path).unwrap().replace(
        "\"seeds\": [\n    4,\n    7\n  ]",
        "\"seeds\": [\n    4,\n    9\n  ]",
    );
    assert_ne!(edited, std::fs::read_to_string(&path).unwrap());
    std::fs::write(&path, edited).unwrap();
    let e = err_text(run_check(&ws.no_data_ctx(), &ws.opts(&sc, false)));
    assert!(e.contains("seeds") && e.contains("--update"), "{e}");
}
