//! Closed-loop pipeline tests on the real nuScenes mini data (data root from
//! NUSCENES_DATAROOT; run from the crate root so `scenarios/` resolves).

mod common;
use common::{ctx, write_scenario};

use sim_eval::eval::run::run_scenario;
use sim_eval::eval::scenario;
use sim_eval::metrics::Metric;

const SMALL_TRAIN: &str = r#"
[planner.train]
encoding = "relative"
epochs = 30
hidden = [64, 64]
seed = 3
"#;

#[test]
fn expert_replay_stays_on_the_log() {
    let cache = tempfile::tempdir().unwrap();
    let sc = scenario::load("expert-replay").unwrap();
    let out = run_scenario(&ctx(cache.path()), &sc).unwrap();
    let a = &out.report.planners[0].aggregate;
    assert_eq!(a.episodes, 39);
    // The controller tracks the log's own future: drift near zero.
    assert!(a.d_mean.median < 0.10, "median d_mean {}", a.d_mean.median);
    assert!(a.d_mean.mean < 0.15, "mean d_mean {}", a.d_mean.mean);
    assert!(a.ol_d_mean.mean < 0.10, "open-loop d {}", a.ol_d_mean.mean);
    assert!(
        a.progress_ratio.mean > 0.98,
        "progress {}",
        a.progress_ratio.mean
    );
    assert_eq!(a.collision_rate, 0.0);
}

#[test]
fn same_seed_gives_identical_report_bytes_with_fresh_training() {
    let dir = tempfile::tempdir().unwrap();
    let body = format!(
        "description = \"determinism\"\nhorizon_s = 4.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 3\n[planner]\n{SMALL_TRAIN}\n[perturbation]\naccel_noise_std = 0.3\nsteer_noise_std = 0.02\nseed = 5\n"
    );
    let path = write_scenario(dir.path(), "det", &body);
    let sc = scenario::load(&path).unwrap();
    let (c1, c2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let a = serde_json::to_vec(&run_scenario(&ctx(c1.path()), &sc).unwrap().report).unwrap();
    let b = serde_json::to_vec(&run_scenario(&ctx(c2.path()), &sc).unwrap().report).unwrap();
    assert_eq!(a, b, "two fresh trainings and runs differ");
    // And from the cache (the second run of the same spec trains nothing).
    let before: Vec<_> = std::fs::read_dir(c1.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let c = serde_json::to_vec(&run_scenario(&ctx(c1.path()), &sc).unwrap().report).unwrap();
    let after: Vec<_> = std::fs::read_dir(c1.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(a, c);
    assert_eq!(before, after, "the cached run must not train again");
}

#[test]
fn rapier_and_kinematic_agree_on_the_expert_replay() {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let mut reports = Vec::new();
    for model in ["kinematic", "rapier2d"] {
        let body = format!(
            "description = \"x\"\nhorizon_s = 6.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 4\n[planner]\nexpert = true\n[dynamics]\nmodel = \"{model}\"\n"
        );
        let path = write_scenario(dir.path(), model, &body);
        reports.push(
            run_scenario(&ctx(cache.path()), &scenario::load(&path).unwrap())
                .unwrap()
                .report,
        );
    }
    let (k, r) = (&reports[0].planners[0], &reports[1].planners[0]);
    for (a, b) in k.episodes.iter().zip(&r.episodes) {
        assert!(
            (a.values[&Metric::DMean] - b.values[&Metric::DMean]).abs() < 0.3,
            "{} {}: kinematic {} vs rapier {}",
            a.scene,
            a.t0_us,
            a.values[&Metric::DMean],
            b.values[&Metric::DMean]
        );
    }
    assert!(
        r.aggregate.d_mean.mean < 0.3,
        "rapier expert replay drifts {}",
        r.aggregate.d_mean.mean
    );
}

fn run_err(body: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let path = write_scenario(dir.path(), "bad", body);
    match scenario::load(&path).and_then(|sc| run_scenario(&ctx(cache.path()), &sc)) {
        Ok(_) => panic!("scenario should fail:\n{body}"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn missing_checkpoint_is_a_clear_error() {
    let e = run_err(
        "description = \"x\"\n[source]\nsplit = \"mini_val\"\n[planner]\ncheckpoint = \"/nonexistent/run\"\n",
    );
    assert!(
        e.contains("/nonexistent/run") && e.contains("does not exist"),
        "{e}"
    );
}

#[test]
fn checkpoint_trained_on_other_data_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    // Train a tiny checkpoint through a scenario, then relabel its data version.
    let body = format!(
        "description = \"x\"\nhorizon_s = 2.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 1\n[planner]\n{SMALL_TRAIN}"
    );
    let path = write_scenario(dir.path(), "t", &body);
    run_scenario(&ctx(cache.path()), &scenario::load(&path).unwrap()).unwrap();
    let ck = std::fs::read_dir(cache.path())
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let cfg = ck.join("config.json");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\"v1.0-mini\"", "\"v1.0-trainval\"");
    std::fs::write(&cfg, text).unwrap();
    sim_eval::learn::checkpoint::reseal(&ck).unwrap();
    let e = run_err(&format!(
        "description = \"x\"\n[source]\nsplit = \"mini_val\"\n[planner]\ncheckpoint = \"{}\"\n",
        ck.display()
    ));
    assert!(
        e.contains("v1.0-trainval") && e.contains("v1.0-mini"),
        "{e}"
    );
    // A corrupt weights file is caught too.
    std::fs::write(ck.join("model.safetensors"), b"not a safetensors file").unwrap();
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\"v1.0-trainval\"", "\"v1.0-mini\"");
    std::fs::write(&cfg, text).unwrap();
    sim_eval::learn::checkpoint::reseal(&ck).unwrap();
    let e = run_err(&format!(
        "description = \"x\"\n[source]\nsplit = \"mini_val\"\n[planner]\ncheckpoint = \"{}\"\n",
        ck.display()
    ));
    assert!(
        e.contains("model.safetensors") && e.contains("corrupt"),
        "{e}"
    );
}

#[test]
fn empty_start_set_is_a_clear_error() {
    let e = run_err(
        "description = \"x\"\nhorizon_s = 60.0\n[source]\nsplit = \"mini_val\"\n[planner]\nexpert = true\n",
    );
    assert!(e.contains("no start") && e.contains("60"), "{e}");
}

#[test]
fn unknown_dynamics_and_unknown_keys_name_the_problem() {
    let e = run_err(
        "description = \"x\"\n[source]\nsplit = \"mini_val\"\n[planner]\nexpert = true\n[dynamics]\nmodel = \"bullet\"\n",
    );
    assert!(e.contains("bullet") && e.contains("rapier2d"), "{e}");
    let e = run_err(
        "description = \"x\"\n[source]\nsplit = \"mini_val\"\nhorizon = 3\n[planner]\nexpert = true\n",
    );
    assert!(e.contains("bad.toml:4") && e.contains("horizon"), "{e}");
}

#[test]
fn perturbed_start_begins_offset_from_the_log() {
    let dir = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let body = "description = \"x\"\nhorizon_s = 3.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 2\n[planner]\nexpert = true\n[perturbation]\nlateral_m = 1.0\nheading_deg = 5.0\n";
    let path = write_scenario(dir.path(), "p", body);
    let out = run_scenario(&ctx(cache.path()), &scenario::load(&path).unwrap()).unwrap();
    // Every start twice (perturbation.both_sides): offset as given, then mirrored.
    assert_eq!(out.traces[0].len(), 8, "2 scenes × 2 starts × 2 sides");
    for (k, tr) in out.traces[0].iter().enumerate() {
        assert_eq!(tr.mirrored, k % 2 == 1);
        let side = if tr.mirrored { -1.0 } else { 1.0 };
        let s = &tr.steps[0];
        let d = (s.sim.pose.x - s.log.x).hypot(s.sim.pose.y - s.log.y);
        assert!((d - 1.0).abs() < 1e-9, "initial offset {d}");
        // Left of the log (y left in its frame), or right of it when mirrored.
        let left = -(s.sim.pose.x - s.log.x) * s.log.yaw.sin()
            + (s.sim.pose.y - s.log.y) * s.log.yaw.cos();
        assert!((left - side).abs() < 1e-9, "{left}");
        let dyaw = sim_eval::data::types::wrap_angle(s.sim.pose.yaw - s.log.yaw);
        assert!((dyaw - side * 5f64.to_radians()).abs() < 1e-9);
    }
}

#[test]
fn two_scenes_give_numbers_but_no_verdict() {
    // mini_val has 2 scenes: with 2 clusters no interval is trustworthy, so every paired
    // difference keeps its numbers and says so instead of holding (docs/metrics.md).
    let cache = tempfile::tempdir().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let body = format!(
        "description = \"x\"\nhorizon_s = 4.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 4\n[planner]\n{SMALL_TRAIN}"
    );
    let path = write_scenario(dir.path(), "two", &body);
    let out = run_scenario(&ctx(cache.path()), &scenario::load(&path).unwrap()).unwrap();
    assert!(!out.report.paired.is_empty());
    for p in &out.report.paired {
        assert_eq!(p.test.scenes, 2);
        assert_eq!(
            p.test.verdict,
            sim_eval::util::stats::Verdict::TooFewScenes,
            "{p:?}"
        );
        assert!(p.test.mean_diff.is_finite());
    }
    let table = sim_eval::output::report::render_table(&out.report);
    assert!(
        table.contains("too few scenes (2) for a verdict"),
        "{table}"
    );
}

/// The compounding factor (docs/metrics.md): closed-loop d(T) over d(T) of the same start
/// driven with the first plan kept; `planner(k)` drives start k alone.
fn factors<'a>(
    planner: impl Fn() -> Box<dyn sim_eval::planner::Planner + 'a>,
    lateral_m: f64,
) -> Vec<f64> {
    use sim_eval::data::types::DrivingLog;
    use sim_eval::observation::LogScene;
    use sim_eval::sim::dynamics::DynamicsKind;
    use sim_eval::sim::log_replay::{LoopConfig, drive_logs, episode_starts};
    let root = common::dataroot();
    let logs: Vec<DrivingLog> =
        sim_eval::eval::train::load_split(&root, "v1.0-mini", "val").unwrap();
    let scene = LogScene::new(&logs[0]);
    let cfg = LoopConfig {
        lateral_m,
        open_loop: true,
        ..LoopConfig::unperturbed(8.0, DynamicsKind::Kinematic)
    };
    let metrics: Vec<_> = episode_starts(&logs[0], 8.0, 0.5, Some(4))
        .into_iter()
        .map(|t0| {
            let p = planner();
            let tr = drive_logs(&[(&scene, t0)], p.as_ref(), &cfg).unwrap();
            sim_eval::metrics::episode_metrics(&tr[0])
        })
        .collect();
    sim_eval::metrics::aggregate(&metrics).compounding.factor
}

#[test]
fn a_planner_that_keeps_its_first_plan_compounds_by_exactly_one_and_an_offset_is_not_growth() {
    use sim_eval::observation::Frame;
    use sim_eval::planner::{ConstantVelocity, KeepFirstPlan};
    static CV: ConstantVelocity = ConstantVelocity { frame: Frame::Ego };
    // Started 1 m beside the log, kept to its first plan: whatever it drifts, replanning
    // added nothing, so the factor is 1 at 1, 2 and 3 s, exactly.
    for lateral in [0.0, 1.0] {
        let f = factors(|| Box::new(KeepFirstPlan::new(&CV)), lateral);
        assert_eq!(f.len(), 3, "{f:?}");
        assert!(f.iter().all(|x| *x == 1.0), "lateral {lateral}: {f:?}");
    }
    // Replanning constant velocity differs from keeping its first plan; the factor is
    // finite and not 1 (it is measured, not assumed).
    let f = factors(|| Box::new(CV), 1.0);
    assert!(
        f.iter().all(|x| x.is_finite()) && f.iter().any(|x| *x != 1.0),
        "{f:?}"
    );
}
