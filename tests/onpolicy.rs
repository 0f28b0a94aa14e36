//! On-policy training (`perturb`, `dagger`) on the real mini data ($NUSCENES_DATAROOT): the
//! perturbed copies' count, labels and moved history, DAgger's dataset growth, and same-seed
//! checkpoint bytes. Networks and epochs are tiny so each test runs in seconds.

mod common;

use std::sync::OnceLock;

use sim_eval::data::types::{DrivingLog, LogSource, Pose2, derive_ego_states};
use sim_eval::data::{LoadOptions, load_nuscenes, split_scenes};
use sim_eval::learn::onpolicy::{dagger_samples, perturbed_window, perturbed_windows};
use sim_eval::learn::train::{DataSpec, TrainMode, TrainSpec, train, train_with_report};
use sim_eval::observation::history::StartOffset;
use sim_eval::observation::scene::LogPath;
use sim_eval::observation::{InputSet, LogScene, Window, build_windows};
use sim_eval::planner::{ConstantVelocity, recovery_plan};
use sim_eval::sim::log_replay::episode_starts;
use sim_eval::util::geometry::{to_local, wrap_angle};

/// The first two scenes of mini_train (ego, annotations; no maps).
fn logs() -> &'static [DrivingLog] {
    static LOGS: OnceLock<Vec<DrivingLog>> = OnceLock::new();
    LOGS.get_or_init(|| {
        let scenes = split_scenes("v1.0-mini", "mini_train").unwrap()[..2].to_vec();
        load_nuscenes(
            &common::dataroot(),
            &LoadOptions {
                version: "v1.0-mini".into(),
                scenes: Some(scenes),
                load_maps: false,
            },
        )
        .unwrap()
    })
}

fn data() -> DataSpec {
    DataSpec {
        version: "v1.0-mini".into(),
        train_scenes: logs().iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    }
}

/// A tiny spec seeing the ego history, the route and the agents.
fn tiny(mode: TrainMode) -> TrainSpec {
    TrainSpec {
        mode,
        epochs: 2,
        hidden: vec![16],
        batch_size: 64,
        inputs: InputSet::parse("ego,route,agents").unwrap(),
        dagger_iterations: 2,
        dagger_start_every_s: 4.0,
        ..TrainSpec::default()
    }
}

fn log_of<'a>(w: &Window) -> &'a DrivingLog {
    logs().iter().find(|l| l.name == w.scene).unwrap()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn ego_state(w: &Window) -> Vec<f64> {
    let i = &w.obs.input;
    let mut v: Vec<f64> = i.past.iter().flatten().copied().collect();
    v.extend([i.speed, i.accel, i.yaw_rate, i.heading]);
    v
}

#[test]
fn perturb_adds_k_copies_labelled_by_the_recovery_expert_with_the_moved_history() {
    let spec = tiny(TrainMode::Perturb);
    let base = build_windows(logs(), &spec.window_options()).unwrap();
    let copies = perturbed_windows(&spec, logs(), &base).unwrap();
    let k = spec.perturb_copies;
    assert_eq!(k, 4);
    assert_eq!(copies.len(), k * base.len());
    let mut laterals = Vec::new();
    for (i, c) in copies.iter().enumerate() {
        let b = &base[i / k];
        assert_eq!((c.scene.as_str(), c.t0_us()), (b.scene.as_str(), b.t0_us()));
        assert!(!c.mirrored && c.obs.input.command == b.obs.input.command);
        // The pose is moved sideways (no along-track shift) within σ_lat and turned within σ_ψ.
        let rel = to_local(&b.obs.origin, c.obs.origin.xy());
        assert!(rel[0].abs() < 1e-9 && rel[1].abs() <= 1.5 + 1e-9, "{rel:?}");
        let dyaw = wrap_angle(c.obs.origin.yaw - b.obs.origin.yaw);
        assert!(dyaw.abs() <= 10f64.to_radians() + 1e-12);
        laterals.push(rel[1]);
        // Labels: the recovery expert from the moved pose, in the planner's frame.
        let path = LogPath::new(log_of(c)).unwrap();
        let want = recovery_plan(
            &path,
            c.t0_us(),
            &c.obs.origin,
            spec.frame,
            spec.recovery_tau_s,
        );
        assert_eq!(c.future, want);
        // The history moved with the start: in the ego frame the past and the kinematics are
        // the log window's own.
        let d = max_abs_diff(&ego_state(c), &ego_state(b));
        assert!(d < 1e-6, "copy {i}: ego state differs by {d}");
        // The scene groups are rebuilt at the moved pose.
        if rel[1].abs() > 0.1 {
            let (fc, fb) = (c.obs.features(spec.inputs), b.obs.features(spec.inputs));
            assert!(max_abs_diff(&fc, &fb) > 0.05, "copy {i}: scene not rebuilt");
        }
    }
    // The offsets are spread over the interval, not one value.
    let (lo, hi) = laterals
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    assert!(lo < -1.0 && hi > 1.0, "lateral offsets in [{lo}, {hi}]");
}

#[test]
fn the_moved_history_reads_nothing_after_t0() {
    let spec = TrainSpec {
        inputs: InputSet::ego(),
        ..tiny(TrainMode::Perturb)
    };
    let log = &logs()[0];
    let base = build_windows(std::slice::from_ref(log), &spec.window_options()).unwrap();
    let w = &base[base.len() / 2];
    let offset = StartOffset {
        lateral_m: 1.2,
        heading_rad: -0.1,
        speed_scale: 1.0,
    };
    let a = perturbed_window(&spec, &LogScene::new(log), w, offset).unwrap();
    // The same log with every pose after t0 thrown 50 m sideways.
    let mut moved = log.clone();
    let samples: Vec<(i64, Pose2)> = log
        .ego
        .iter()
        .map(|e| {
            let p = e.pose;
            let dy = if e.t_us > w.t0_us() { 50.0 } else { 0.0 };
            (e.t_us, Pose2::new(p.x, p.y + dy, p.yaw))
        })
        .collect();
    moved.ego = derive_ego_states(&samples);
    let b = perturbed_window(&spec, &LogScene::new(&moved), w, offset).unwrap();
    assert_eq!(ego_state(&a), ego_state(&b), "the history read the future");
    // The labels do read the future (the path to rejoin): they must change.
    assert!((a.future[5][1] - b.future[5][1]).abs() > 10.0);
}

#[test]
fn copies_with_zero_sigma_equal_their_windows() {
    let spec = TrainSpec {
        perturb_lateral_m: 0.0,
        perturb_heading_deg: 0.0,
        ..tiny(TrainMode::Perturb)
    };
    let base = build_windows(logs(), &spec.window_options()).unwrap();
    let copies = perturbed_windows(&spec, logs(), &base).unwrap();
    let mut worst: f64 = 0.0;
    for (i, c) in copies.iter().enumerate() {
        let b = &base[i / spec.perturb_copies];
        assert_eq!(c.obs.origin, b.obs.origin);
        let d = max_abs_diff(&c.obs.features(spec.inputs), &b.obs.features(spec.inputs));
        assert!(d < 1e-6, "copy {i}: features differ by {d}");
        let f = |w: &Window| w.future.iter().flatten().copied().collect::<Vec<f64>>();
        let d = max_abs_diff(&f(c), &f(b));
        worst = worst.max(d);
        // On the log the recovery labels are the log future; at real map coordinates
        // (≈ 10³ m from the origin) the Frenet round trip costs ~1e-6 m.
        assert!(
            d < 1e-5,
            "copy {i}: labels differ from the log future by {d}"
        );
    }
    eprintln!("zero-sigma copies: labels within {worst:.2e} m of the log future");
    // With σ > 0 the same windows' copies do differ.
    let spread = perturbed_windows(&tiny(TrainMode::Perturb), logs(), &base).unwrap();
    let moved = spread
        .iter()
        .zip(&copies)
        .filter(|(a, b)| (a.future[5][1] - b.future[5][1]).abs() > 0.1)
        .count();
    assert!(
        moved > spread.len() / 2,
        "{moved} of {} moved",
        spread.len()
    );
}

#[test]
fn perturb_trains_on_windows_and_copies_mirrored_and_repeats_for_a_seed() {
    let spec = tiny(TrainMode::Perturb);
    let n = build_windows(logs(), &spec.window_options()).unwrap().len();
    let (a, report) = train_with_report(&spec, logs(), data(), None).unwrap();
    assert_eq!(
        report.dataset_sizes(),
        vec![2 * (n + spec.perturb_copies * n)]
    );
    let b = train(&spec, logs(), data(), None).unwrap();
    assert!(a.weights == b.weights, "same seed, other weights");
    assert_eq!(
        serde_json::to_string(&a.config).unwrap(),
        serde_json::to_string(&b.config).unwrap()
    );
    let c = train(&TrainSpec { seed: 1, ..spec }, logs(), data(), None).unwrap();
    assert!(a.weights != c.weights);
    // And not the bc planner.
    let bc = train(&tiny(TrainMode::Bc), logs(), data(), None).unwrap();
    assert!(a.weights != bc.weights);
}

#[test]
fn dagger_grows_by_one_sample_per_replan_and_repeats_for_a_seed() {
    let spec = tiny(TrainMode::Dagger);
    let n = build_windows(logs(), &spec.window_options()).unwrap().len();
    let episodes: usize = logs()
        .iter()
        .map(|l| episode_starts(l, spec.dagger_horizon_s, spec.dagger_start_every_s, None).len())
        .sum();
    assert!(episodes >= 2, "{episodes} episodes");
    // 8 s at one replan per 0.5 s; mirrored.
    let per_iteration = episodes * 16;
    let (a, report) = train_with_report(&spec, logs(), data(), None).unwrap();
    let sizes = report.dataset_sizes();
    let want: Vec<usize> = (0..=spec.dagger_iterations)
        .map(|i| 2 * (n + i * per_iteration))
        .collect();
    assert_eq!(sizes, want);
    for (i, f) in report.fits.iter().enumerate().skip(1) {
        assert_eq!(
            (f.iteration, f.episodes, f.new_samples),
            (i, episodes, per_iteration)
        );
        assert_eq!(f.beta, Some(0.5 * 0.5f64.powi(i as i32 - 1)));
    }
    assert_eq!(a.config.train.mode, TrainMode::Dagger);
    let b = train(&spec, logs(), data(), None).unwrap();
    assert!(a.weights == b.weights, "same seed, other weights");
    assert_eq!(
        serde_json::to_string(&a.config).unwrap(),
        serde_json::to_string(&b.config).unwrap()
    );
    let c = train(&TrainSpec { seed: 3, ..spec }, logs(), data(), None).unwrap();
    assert!(a.weights != c.weights);
}

#[test]
fn dagger_labels_the_visited_states_with_the_recovery_expert() {
    // A planner that ignores the road (constant velocity) from perturbed starts wanders off
    // the log: its states are labelled from where it is, not from the log.
    let spec = TrainSpec {
        inputs: InputSet::ego(),
        dagger_beta0: 0.0,
        ..tiny(TrainMode::Dagger)
    };
    let cv = ConstantVelocity { frame: spec.frame };
    let (w, episodes) = dagger_samples(&spec, logs(), &cv, 1).unwrap();
    assert_eq!(w.len(), episodes * 16);
    let mut off = 0;
    for s in &w {
        let path = LogPath::new(log_of(s)).unwrap();
        let want = recovery_plan(
            &path,
            s.t0_us(),
            &s.obs.origin,
            spec.frame,
            spec.recovery_tau_s,
        );
        for k in 0..6 {
            let e = (s.future[k][0] - want[k][0]).hypot(s.future[k][1] - want[k][1]);
            assert!(e < 1e-9, "{} t {}: {e}", s.scene, s.t0_us());
        }
        if path.drift(s.obs.origin.xy(), s.t0_us())[0].abs() > 0.2 {
            off += 1;
        }
    }
    assert!(
        off > w.len() / 4,
        "only {off} of {} states off the log",
        w.len()
    );
    // The same call again: the same samples, in the same order.
    let (again, _) = dagger_samples(&spec, logs(), &cv, 1).unwrap();
    assert!(again == w);
}

#[test]
fn dagger_on_highway_env_is_a_clear_error() {
    let mut log = logs()[0].clone();
    log.source = LogSource::HighwayEnv;
    log.name = "highway-demo-0".into();
    let spec = TrainSpec {
        inputs: InputSet::ego(),
        ..tiny(TrainMode::Dagger)
    };
    let e = format!("{:#}", train(&spec, &[log], data(), None).err().unwrap());
    assert!(
        e.contains("dagger") && e.contains("highway-env") && e.contains("highway-demo-0"),
        "{e}"
    );
}

#[test]
fn bad_on_policy_settings_are_named() {
    let cases: Vec<(TrainSpec, &str)> = vec![
        (
            TrainSpec {
                perturb_copies: 0,
                ..TrainSpec::default()
            },
            "perturb_copies",
        ),
        (
            TrainSpec {
                perturb_lateral_m: f64::NAN,
                ..TrainSpec::default()
            },
            "perturb_lateral_m",
        ),
        (
            TrainSpec {
                perturb_heading_deg: -1.0,
                ..TrainSpec::default()
            },
            "perturb_heading_deg",
        ),
        (
            TrainSpec {
                dagger_iterations: 0,
                ..TrainSpec::default()
            },
            "dagger_iterations",
        ),
        (
            TrainSpec {
                dagger_beta0: 1.5,
                ..TrainSpec::default()
            },
            "dagger_beta0",
        ),
        (
            TrainSpec {
                recovery_tau_s: 0.0,
                ..TrainSpec::default()
            },
            "recovery_tau_s",
        ),
        (
            TrainSpec {
                dagger_steer_noise_std: f64::INFINITY,
                ..TrainSpec::default()
            },
            "dagger_steer_noise_std",
        ),
    ];
    for (spec, field) in cases {
        let e = spec.validate().unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
    TrainSpec::default().validate().unwrap();
}

#[test]
fn a_bc_spec_serialises_as_before_and_modes_parse_lower_case() {
    let bc = serde_json::to_value(TrainSpec::default()).unwrap();
    let keys: Vec<&String> = bc.as_object().unwrap().keys().collect();
    assert!(
        keys.iter()
            .all(|k| !k.starts_with("perturb") && !k.starts_with("dagger") && *k != "mode"),
        "{keys:?}"
    );
    let d: TrainSpec =
        serde_json::from_str(r#"{"mode": "dagger", "dagger_iterations": 2}"#).unwrap();
    assert_eq!((d.mode, d.dagger_iterations), (TrainMode::Dagger, 2));
    let v = serde_json::to_value(&d).unwrap();
    assert_eq!(v["mode"], "dagger");
    assert_eq!(serde_json::from_value::<TrainSpec>(v).unwrap(), d);
    let e = serde_json::from_str::<TrainSpec>(r#"{"mode": "DAgger"}"#)
        .unwrap_err()
        .to_string();
    assert!(e.contains("DAgger") && e.contains("perturb"), "{e}");
}

/// The time of one DAgger iteration (rollouts with labels, then retraining on the aggregate)
/// on all of mini_train with the default network and epochs. Printed, not asserted:
/// `cargo test --release --test onpolicy -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_one_dagger_iteration_on_mini_train() {
    let logs = load_nuscenes(
        &common::dataroot(),
        &LoadOptions {
            version: "v1.0-mini".into(),
            scenes: Some(split_scenes("v1.0-mini", "mini_train").unwrap()),
            load_maps: false,
        },
    )
    .unwrap();
    for inputs in ["ego", "ego,route,agents"] {
        let spec = TrainSpec {
            inputs: InputSet::parse(inputs).unwrap(),
            ..TrainSpec::default()
        };
        let f =
            sim_eval::learn::onpolicy::bench_dagger_iteration(&spec, &logs, "v1.0-mini").unwrap();
        eprintln!(
            "dagger iteration 1 on mini_train ({} scenes), inputs {inputs}, {} epochs, hidden {:?}: \
             {} rollouts, {} new samples, {} training samples; rollouts {:.2} s, fit {:.2} s, total {:.2} s",
            logs.len(),
            spec.epochs,
            spec.hidden,
            f.episodes,
            f.new_samples,
            f.dataset_size,
            f.rollout_s,
            f.fit_s,
            f.rollout_s + f.fit_s
        );
    }
}

#[test]
fn the_planner_cache_keys_and_reloads_an_on_policy_planner() {
    use sim_eval::eval::planners::{cached_planner, training_key};
    let cache = tempfile::tempdir().unwrap();
    let ctx = common::ctx(cache.path());
    let dagger = tiny(TrainMode::Dagger);
    let bc = tiny(TrainMode::Bc);
    let key = |s: &TrainSpec| training_key(s, "v1.0-mini", logs());
    assert_ne!(key(&dagger), key(&bc));
    assert_ne!(key(&dagger), key(&tiny(TrainMode::Perturb)));
    let trained = cached_planner(&ctx, &dagger, "v1.0-mini", logs()).unwrap();
    let direct = train(&dagger, logs(), data(), None).unwrap();
    assert_eq!(trained.mlp, direct.planner.mlp);
    let again = cached_planner(&ctx, &dagger, "v1.0-mini", logs()).unwrap();
    assert_eq!(again.mlp, trained.mlp);
}

#[test]
fn train_mode_on_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let run = |mode: &str, out: &str| {
        std::process::Command::new(common::sim_eval_bin())
            .args(["train", "--mode", mode, "--epochs", "2", "--hidden", "16"])
            .args(["--out", dir.path().join(out).to_str().unwrap()])
            .env(sim_eval::data::DATAROOT_ENV, common::dataroot())
            .output()
            .unwrap()
    };
    for (mode, a, b) in [("dagger", "d1", "d2"), ("perturb", "p1", "p2")] {
        for out in [a, b] {
            let o = run(mode, out);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
        let read = |o: &str, f: &str| std::fs::read(dir.path().join(o).join(f)).unwrap();
        assert!(read(a, "model.safetensors") == read(b, "model.safetensors"));
        let cfg: serde_json::Value = serde_json::from_slice(&read(a, "config.json")).unwrap();
        assert_eq!(cfg["train"]["mode"], mode);
    }
    let o = run("DAgger", "bad");
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("DAgger") && e.contains("dagger") && !e.contains("panicked"),
        "{e}"
    );
    assert!(!dir.path().join("bad").exists());
}
