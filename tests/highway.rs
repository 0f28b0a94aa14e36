//! The highway-env backend through the pyo3 bridge. These need the venv with the pinned
//! requirements (`$VIRTUAL_ENV`, else the repository's `.venv`, which `scripts/test` makes);
//! without one they fail (never skip) with a message saying so.

mod common;
use common::venv;

use std::path::Path;
use std::process::Command;

use pyo3::Python;
use sim_eval::metrics::episode_metrics;
use sim_eval::observation::{Frame, Normalizer, WindowOptions, build_windows};
use sim_eval::planner::{ConstantVelocity, LinearRegression};
use sim_eval::sim::control::ControllerParams;
use sim_eval::sim::highway::{
    Bridge, EXPERT_MAX_HORIZON_S, HighwayConfig, SimFrame, bench_bridge, bench_bridge_paired,
    collect_demos, run_episode,
};
use sim_eval::util::python::resolve_python_env;

/// The embedded interpreter runs one thread at a time anyway (the GIL); holding this lock
/// keeps the tests from interleaving, so the throughput test measures an idle interpreter.

/// highway-fast-v0, few vehicles, 10 s.
fn small() -> HighwayConfig {
    HighwayConfig {
        vehicles_count: 6,
        duration_s: 10.0,
        seeds: vec![3],
        ..HighwayConfig::default()
    }
}

#[test]
fn highway_seeded_episode_is_deterministic() {
    let (_lock, env) = venv();
    let cfg = small();
    let planner = ConstantVelocity { frame: Frame::Ego };
    let ctrl = ControllerParams::default();
    let a = run_episode(&env, &cfg, 3, &planner, &ctrl).unwrap();
    let b = run_episode(&env, &cfg, 3, &planner, &ctrl).unwrap();
    let ja = serde_json::to_vec(&a.trace).unwrap();
    let jb = serde_json::to_vec(&b.trace).unwrap();
    assert!(ja == jb, "two runs of seed 3 gave different traces");
    let (ma, mb) = (episode_metrics(&a.trace), episode_metrics(&b.trace));
    assert_eq!(
        serde_json::to_vec(&ma).unwrap(),
        serde_json::to_vec(&mb).unwrap()
    );
    assert_eq!(a.lane_offset_mean.to_bits(), b.lane_offset_mean.to_bits());

    // The trace is 10 Hz from t = 0, at most 10 s, starting on the expert.
    let steps = &a.trace.steps;
    assert!(
        steps.len() >= 2 && steps.len() <= 101,
        "{} steps",
        steps.len()
    );
    for (j, s) in steps.iter().enumerate() {
        assert_eq!(s.t_us, j as i64 * 100_000);
        assert!(s.offroad.is_some());
    }
    assert_eq!(steps[0].sim.pose, steps[0].log);
    if steps.len() < 101 {
        assert!(
            steps.last().unwrap().collision,
            "a trace shorter than the duration must end in a crash"
        );
    }
    // Replans every 0.5 s with a start point and 6 waypoints.
    assert_eq!(a.trace.replans[0].t_us, 0);
    assert!(
        a.trace
            .replans
            .iter()
            .all(|r| r.t_us % 500_000 == 0 && r.closed_loop.len() == 7)
    );
    assert!(!a.lanes.is_empty() && a.lanes.iter().all(|l| l.len() >= 2));
    assert!(a.expert_log.ego.len() >= 2 && !a.agents.is_empty());
    let m = ma;
    println!(
        "seed 3: {} steps, d_mean {:.2} m, d_final {:.2} m, ttd {:.1} s, ol_d_mean {:.2} m, collision {}, offroad {:?}, \
         progress {:.2}, speed err {:.2} m/s, lane offset {:.2} m, lane heading err {:.3} rad",
        steps.len(),
        m.drift.d_mean,
        m.drift.d_final,
        m.drift.time_to_divergence_s,
        m.drift.ol_d_mean,
        m.safety.collision,
        m.safety.offroad,
        m.progress.progress_ratio,
        m.progress.speed_err_mean,
        a.lane_offset_mean,
        a.lane_heading_err_mean
    );
    // Constant velocity on a straight highway at 25 m/s stays in its lane.
    assert!(
        a.lane_offset_mean < 0.5,
        "lane offset {}",
        a.lane_offset_mean
    );
}

#[test]
fn highway_collect_demos_gives_plausible_logs_that_train() {
    let (_lock, env) = venv();
    let cfg = small();
    let logs = collect_demos(&env, &cfg, 3, 10).unwrap();
    assert_eq!(logs.len(), 3);
    for (k, log) in logs.iter().enumerate() {
        assert_eq!(log.name, format!("highway-highway-fast-v0-seed{}", 10 + k));
        assert!(log.map.is_none());
        // 10 Hz ego states, 10 s unless the expert crashed.
        assert!(log.ego.windows(2).all(|w| w[1].t_us - w[0].t_us == 100_000));
        assert!(
            log.ego.len() > 50,
            "{}: {} ego states",
            log.name,
            log.ego.len()
        );
        for e in &log.ego {
            assert!(
                (15.0..=35.0).contains(&e.speed),
                "{}: speed {} at {} µs",
                log.name,
                e.speed,
                e.t_us
            );
        }
        // Keyframes every 0.5 s from t = 0.
        assert_eq!(log.keyframes[0], 0);
        assert!(
            log.keyframes
                .windows(2)
                .all(|w| log.ego[w[1]].t_us - log.ego[w[0]].t_us == 500_000)
        );
        assert_eq!(log.keyframes.len(), (log.ego.len() - 1) / 5 + 1);
        assert!(!log.agents.is_empty());
        for a in &log.agents {
            assert_eq!(a.size, [2.0, 5.0, 1.5]);
            assert!(a.poses.iter().all(|p| p.t_us % 500_000 == 0));
        }
    }
    // They feed the training pipeline: protocol windows, and a baseline fitted on them
    // drives a closed-loop episode.
    let windows = build_windows(&logs, &WindowOptions::default()).unwrap();
    assert!(windows.len() >= 3 * 10, "{} windows", windows.len());
    let feats: Vec<_> = windows.iter().map(|w| w.input().features()).collect();
    let lr = LinearRegression::fit(&windows, &Normalizer::fit(&feats)).unwrap();
    let ep = run_episode(&env, &cfg, 3, &lr, &ControllerParams::default()).unwrap();
    let m = episode_metrics(&ep.trace);
    println!(
        "linear regression on 3 demos, seed 3: {} steps, d_mean {:.2} m, collision {}, progress {:.2}, lane offset {:.2} m",
        ep.trace.steps.len(),
        m.drift.d_mean,
        m.safety.collision,
        m.progress.progress_ratio,
        ep.lane_offset_mean
    );
    assert!(m.drift.d_mean.is_finite() && m.progress.progress_ratio.is_finite());
}

/// Set for the child process of the missing-highway-env test.
const CHILD_ENV: &str = "SIM_EVAL_HIGHWAY_MISSING_ENV_CHILD";

/// Runs [`child_missing_highway_env`] in a fresh process: an embedded interpreter keeps its
/// `sys.path` and imported modules, so the check cannot share a process with tests that
/// imported highway-env from the real venv.
#[test]
fn highway_missing_highway_env_names_the_install_command() {
    let exe = std::env::current_exe().unwrap();
    // An embedded interpreter finds its prefix through PATH: a venv's bin/ there (an
    // activated venv, or CI's) would make the real site-packages visible to the child.
    let path: Vec<std::path::PathBuf> =
        std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default())
            .filter(|d| !d.parent().is_some_and(|p| p.join("pyvenv.cfg").is_file()))
            .collect();
    let out = Command::new(exe)
        .env(CHILD_ENV, "1")
        .env("PATH", std::env::join_paths(path).unwrap())
        .env_remove("VIRTUAL_ENV")
        .args([
            "--exact",
            "child_missing_highway_env",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "child failed:\n{text}");
    assert!(
        text.contains("1 passed"),
        "the child test did not run:\n{text}"
    );
}

#[test]
#[ignore = "helper: run in a fresh process by highway_missing_highway_env_names_the_install_command"]
fn child_missing_highway_env() {
    if std::env::var_os(CHILD_ENV).is_none() {
        // Run with --include-ignored in a shared process: the interpreter there may have
        // imported highway-env already, so the check only means something in the parent's
        // fresh process.
        println!(
            "skipped here: runs in a fresh process under highway_missing_highway_env_names_the_install_command"
        );
        return;
    }
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("lib/python3.11/site-packages")).unwrap();
    let env = resolve_python_env(Some(d.path())).unwrap();
    let e = run_episode(
        &env,
        &small(),
        0,
        &ConstantVelocity { frame: Frame::Ego },
        &ControllerParams::default(),
    )
    .unwrap_err()
    .to_string();
    println!("error: {e}");
    assert!(
        e.contains("sim_eval_highway") && e.contains(&d.path().display().to_string()),
        "{e}"
    );
    assert!(e.contains("pip install -r python/requirements.txt"), "{e}");
    let e = collect_demos(&env, &small(), 1, 0).unwrap_err().to_string();
    assert!(e.contains("pip install -r python/requirements.txt"), "{e}");
    // A venv that does not exist at all.
    let e = resolve_python_env(Some(Path::new("/nonexistent/venv-for-highway")))
        .unwrap_err()
        .to_string();
    assert!(e.contains("pip install"), "{e}");
}

/// The interleaved bridge measurement: one bridge round, then the Rust side, per round, in
/// that order; the Rust side's value is kept as given and its error stops the measurement.
#[test]
fn highway_bridge_paired_interleaves_the_rounds() {
    let (_lock, env) = venv();
    let cfg = HighwayConfig {
        vehicles_count: 5,
        ..HighwayConfig::default()
    };
    let mut calls = 0;
    let rounds = bench_bridge_paired(&env, &cfg, 0, 20, 3, || {
        calls += 1;
        Ok(calls as f64)
    })
    .unwrap();
    assert_eq!(calls, 3);
    assert_eq!(rounds.len(), 3);
    for (k, [hw, rust]) in rounds.iter().enumerate() {
        assert!(hw.is_finite() && *hw > 0.0, "{rounds:?}");
        assert_eq!(*rust, (k + 1) as f64);
    }
    let mut calls = 0;
    let err = bench_bridge_paired(&env, &cfg, 0, 20, 3, || {
        calls += 1;
        anyhow::ensure!(calls < 2, "rust side failed in round {calls}");
        Ok(0.0)
    })
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("rust side failed in round 2"),
        "{err:#}"
    );
    assert_eq!(calls, 2);
}

/// Bridge throughput against pure Python in one run (printed; see the report). Timings
/// are reported, not asserted: they depend on the machine.
#[test]
fn highway_bridge_throughput_against_pure_python() {
    let (_lock, env) = venv();
    for cfg in [
        HighwayConfig {
            vehicles_count: 20,
            ..HighwayConfig::default()
        },
        HighwayConfig {
            env_id: "highway-v0".into(),
            simulation_frequency: 15,
            vehicles_count: 50,
            lanes_count: 4,
            ..HighwayConfig::default()
        },
    ] {
        let frames = if cfg.env_id == "highway-v0" { 90 } else { 200 };
        let b = bench_bridge(&env, &cfg, 0, frames).unwrap();
        // A whole episode: expert run + closed loop (constant velocity) + open-loop counterpart.
        let short = HighwayConfig {
            duration_s: frames as f64 / cfg.simulation_frequency as f64,
            ..cfg.clone()
        };
        let start = std::time::Instant::now();
        let ep = run_episode(
            &env,
            &short,
            0,
            &ConstantVelocity { frame: Frame::Ego },
            &ControllerParams::default(),
        )
        .unwrap();
        let secs = start.elapsed().as_secs_f64();
        let sim_s = 2.0 * ep.trace.steps.len() as f64 * 0.1;
        println!(
            "{} @ {} Hz, {} vehicles: bridge {:.1} frames/s = {:.1} policy steps/s; pure Python env.step on the same env \
             {:.1} frames/s = {:.1} policy steps/s; highway-env's own policy-rate env.step (Kinematics observation) from \
             pure Python {:.1} policy steps/s; run_episode {:.1} simulated s per s ({:.1} policy steps/s)",
            b.env_id,
            cfg.simulation_frequency,
            cfg.vehicles_count,
            b.bridge_frames_per_s,
            b.bridge_policy_steps_per_s,
            b.python_frames_per_s,
            b.python_frames_per_s * cfg.policy_frequency as f64 / cfg.simulation_frequency as f64,
            b.python_policy_steps_per_s,
            sim_s / secs,
            sim_s / secs * cfg.policy_frequency as f64
        );
        assert!(b.bridge_frames_per_s.is_finite() && b.bridge_frames_per_s > 0.0);
        assert!(b.python_frames_per_s.is_finite() && b.python_frames_per_s > 0.0);
        assert!(b.python_policy_steps_per_s.is_finite() && b.python_policy_steps_per_s > 0.0);
    }
}

/// Follows the expert's path in the world: it dead-reckons the ego's world position from
/// its translate-frame history (p(t) = p(t − 0.5 s) − past[3], starting on the expert at
/// t = 0; exact when replans fall every 0.5 s on a simulation frame) and returns the
/// expert's next 3 s of positions relative to it. Tracking it keeps the ego on the expert's
/// path if signs, scaling, geometry and timing of the loop are right.
struct ExpertPath {
    log: sim_eval::data::types::DrivingLog,
    pos: std::sync::Mutex<Option<(i64, [f64; 2])>>,
}

impl sim_eval::planner::Planner for ExpertPath {
    fn name(&self) -> String {
        "expert-path".into()
    }
    fn frame(&self) -> Frame {
        Frame::Translate
    }
    fn plan(&self, obs: &sim_eval::observation::Observation) -> sim_eval::planner::Plan {
        let input = &obs.input;
        let (first, last) = self.log.time_span();
        let at = |t: i64| self.log.ego_pose_at(t.clamp(first, last)).unwrap().xy();
        let mut g = self.pos.lock().unwrap();
        let (t, p) = match *g {
            None => (0, at(0)),
            Some((t, p)) => (
                t + 500_000,
                [p[0] - input.past[3][0], p[1] - input.past[3][1]],
            ),
        };
        *g = Some((t, p));
        std::array::from_fn(|j| {
            let q = at(t + (j as i64 + 1) * 500_000);
            [q[0] - p[0], q[1] - p[1]]
        })
    }
}

#[test]
fn highway_following_the_expert_path_stays_on_it() {
    let (_lock, env) = venv();
    for (cfg, seeds) in [
        (
            HighwayConfig {
                vehicles_count: 15,
                duration_s: 15.0,
                ..HighwayConfig::default()
            },
            [1, 2],
        ),
        (
            HighwayConfig {
                env_id: "roundabout-v0".into(),
                duration_s: 12.0,
                ..HighwayConfig::default()
            },
            [1, 2],
        ),
        (
            HighwayConfig {
                env_id: "merge-v0".into(),
                duration_s: 12.0,
                ..HighwayConfig::default()
            },
            [1, 2],
        ),
    ] {
        for seed in seeds {
            let log = collect_demos(&env, &cfg, 1, seed).unwrap().remove(0);
            let planner = ExpertPath {
                log,
                pos: Default::default(),
            };
            let ep = run_episode(&env, &cfg, seed, &planner, &ControllerParams::default()).unwrap();
            let m = episode_metrics(&ep.trace);
            let lat_max = ep
                .trace
                .steps
                .iter()
                .map(|s| sim_eval::util::geometry::to_local(&s.log, s.sim.pose.xy())[1].abs())
                .fold(0.0, f64::max);
            assert!(
                !m.safety.collision && m.drift.d_mean < 0.5 && m.drift.d_max < 2.0 && lat_max < 1.5,
                "{} seed {seed}: {m:?}",
                cfg.env_id
            );
            println!(
                "{} seed {seed}: {} steps, d_mean {:.2} m, d_max {:.2} m, max lateral {:.2} m, ol_d_mean {:.2} m, collision {}, \
                 lane offset {:.2} m, heading err {:.3} rad, comfortable {} {:?}",
                cfg.env_id,
                ep.trace.steps.len(),
                m.drift.d_mean,
                m.drift.d_max,
                lat_max,
                m.drift.ol_d_mean,
                m.safety.collision,
                ep.lane_offset_mean,
                ep.lane_heading_err_mean,
                m.comfort.comfortable,
                m.comfort.comfort_violations
            );
        }
    }
}

/// Straight ahead at 40 m/s: it rear-ends the traffic.
struct Rush;

impl sim_eval::planner::Planner for Rush {
    fn name(&self) -> String {
        "rush".into()
    }
    fn frame(&self) -> Frame {
        Frame::Ego
    }
    fn plan(&self, _obs: &sim_eval::observation::Observation) -> sim_eval::planner::Plan {
        std::array::from_fn(|j| [20.0 * (j + 1) as f64, 0.0])
    }
}

#[test]
fn highway_a_crash_ends_the_episode() {
    let (_lock, env) = venv();
    for f in [10, 15] {
        let cfg = HighwayConfig {
            vehicles_count: 30,
            duration_s: 30.0,
            simulation_frequency: f,
            ..HighwayConfig::default()
        };
        let ep = run_episode(&env, &cfg, 0, &Rush, &ControllerParams::default()).unwrap();
        let steps = &ep.trace.steps;
        let m = episode_metrics(&ep.trace);
        println!(
            "{f} Hz: crash after {} steps, first_collision_s {:?}, partner {:?}, d_final {:.1} m, progress {:.2}",
            steps.len(),
            m.safety.first_collision_s,
            steps.last().unwrap().collided_with,
            m.drift.d_final,
            m.progress.progress_ratio
        );
        assert!(steps.len() < 301, "no crash in 30 s at 40 m/s");
        assert!(
            steps.last().unwrap().collision
                && steps[..steps.len() - 1].iter().all(|s| !s.collision)
        );
        assert_eq!(
            m.safety.first_collision_s,
            Some((steps.len() - 1) as f64 * 0.1)
        );
        assert!(m.safety.collision && m.drift.d_final.is_finite());
        assert_eq!(steps.last().unwrap().collided_with.len(), 1);
        assert!(
            steps
                .iter()
                .enumerate()
                .all(|(j, s)| s.t_us == j as i64 * 100_000)
        );
    }
}

// ---- The IDM/MOBIL expert queried from any state (DAgger labels) ----

/// Every number of a frame, as bits (`==` on f64 would equate 0.0 and −0.0).
fn frame_bits(f: &SimFrame) -> Vec<u64> {
    let mut v = vec![
        f.t_us as u64,
        f.pose.x.to_bits(),
        f.pose.y.to_bits(),
        f.pose.yaw.to_bits(),
        f.speed.to_bits(),
        f.crashed as u64,
        f.on_road as u64,
        f.lane_offset.to_bits(),
        f.lane_heading.to_bits(),
        f.neighbours.len() as u64,
    ];
    for n in &f.neighbours {
        v.extend([
            n.id,
            n.pose.x.to_bits(),
            n.pose.y.to_bits(),
            n.pose.yaw.to_bits(),
            n.speed.to_bits(),
            n.length.to_bits(),
            n.width.to_bits(),
        ]);
    }
    v
}

/// (a) Two environments on the same seed, stepped with the same actions; one is queried
/// every 5 frames. Their frames and random generators stay identical bit for bit, and a
/// query leaves the queried frame itself unchanged.
#[test]
fn highway_expert_query_does_not_disturb_the_environment() {
    let (_lock, env) = venv();
    for (env_id, seed) in [("highway-fast-v0", 1), ("roundabout-v0", 2)] {
        let cfg = HighwayConfig {
            env_id: env_id.into(),
            vehicles_count: 20,
            ..HighwayConfig::default()
        };
        Python::attach(|py| {
            let queried = Bridge::make(py, &env, &cfg, seed).unwrap();
            let plain = Bridge::make(py, &env, &cfg, seed).unwrap();
            let (mut fq, mut fp) = (queried.state(0).unwrap(), plain.state(0).unwrap());
            let mut queries = 0;
            for k in 0..=60 {
                assert_eq!(frame_bits(&fq), frame_bits(&fp), "{env_id}: frame {k}");
                let rng = queried.rng_fingerprint().unwrap();
                assert_eq!(
                    rng,
                    plain.rng_fingerprint().unwrap(),
                    "{env_id}: rng at frame {k}"
                );
                if k % 5 == 0 {
                    let plan = queried.expert_plan(3.0, 0.5).unwrap();
                    assert_eq!(plan.len(), 6);
                    queries += 1;
                    let again = queried.state(fq.t_us).unwrap();
                    assert_eq!(
                        frame_bits(&again),
                        frame_bits(&fq),
                        "{env_id}: query at frame {k}"
                    );
                    assert_eq!(
                        queried.rng_fingerprint().unwrap(),
                        rng,
                        "{env_id}: the query at frame {k} moved a random generator"
                    );
                }
                // (A crash ends nothing here: highway-env keeps stepping, and the frames must
                // still agree.) Varied actions, so the ego weaves, speeds up and brakes among the traffic.
                let (a, s) = (0.4 * (k as f64 * 0.2).sin(), 0.03 * (k as f64 * 0.15).sin());
                let t = cfg.frame_time_us(k + 1);
                fq = queried.step(a, s, t).unwrap();
                fp = plain.step(a, s, t).unwrap();
            }
            println!(
                "{env_id} seed {seed}: {queries} queries, frames identical through {} µs (crashed: {})",
                fq.t_us, fq.crashed
            );
            assert_eq!(queries, 13);
        });
    }
}

/// (a') The fast query (a copy of the road only, stepped by `road.act` / `road.step`, with
/// per-frame neighbour tables) equals the reference query (a deep copy of the whole
/// environment stepped with `env.step`, `expert_plan_reference`) bit for bit: the two
/// answers' Python `repr` (round-trip exact for floats, and it tells −0.0 from 0.0) agree
/// at states along drives on every supported env_id, at 10 and 15 Hz, with a weaving ego
/// and with the IDM expert driving, over 3 s at 0.5 s and 1 s at 0.1 s. The reference
/// also checks that every `env.step` of its copy advanced exactly one simulation frame.
#[test]
fn highway_fast_expert_query_equals_the_full_env_step_query() {
    use pyo3::types::PyAnyMethods;
    let (_lock, env) = venv();
    let cases: [(&str, u32, u64, bool); 6] = [
        ("highway-fast-v0", 10, 0, false),
        ("highway-fast-v0", 15, 1, false),
        ("highway-fast-v0", 10, 4, true),
        ("highway-v0", 10, 2, false),
        ("merge-v0", 10, 0, false),
        ("roundabout-v0", 10, 3, false),
    ];
    let mut compared = 0;
    for (env_id, f, seed, idm) in cases {
        let cfg = HighwayConfig {
            env_id: env_id.into(),
            simulation_frequency: f,
            vehicles_count: 20,
            ..HighwayConfig::default()
        };
        Python::attach(|py| {
            let b = Bridge::make(py, &env, &cfg, seed).unwrap();
            if idm {
                b.use_idm_expert().unwrap();
            }
            let mut crashed = false;
            for k in 0..=48 {
                if k % 6 == 0 {
                    for (h, e) in [(3.0, 0.5), (1.0, 0.1)] {
                        let fast = b.call("expert_plan", (b.handle(), h, e)).unwrap();
                        let full = b.call("expert_plan_reference", (b.handle(), h, e)).unwrap();
                        let (fast, full) = (fast.repr().unwrap(), full.repr().unwrap());
                        assert_eq!(
                            fast.to_string(),
                            full.to_string(),
                            "{env_id} @ {f} Hz seed {seed} (idm {idm}), frame {k}, ({h}, {e})"
                        );
                        compared += 1;
                    }
                }
                let (a, s) = (0.5 * (k as f64 * 0.3).sin(), 0.06 * (k as f64 * 0.2).sin());
                crashed |= b.step(a, s, cfg.frame_time_us(k + 1)).unwrap().crashed;
            }
            println!("{env_id} @ {f} Hz seed {seed} (idm {idm}): equal; ego crashed: {crashed}");
        });
    }
    assert_eq!(compared, 6 * 9 * 2);
}

/// (b) At the start of an episode, with the ego already the IDM expert, the query equals the
/// expert run's own positions at 0.5 … 3.0 s bit for bit: the query steps a deep copy (the
/// same floats) with `env.step` as the expert run does, and its fresh `IDMVehicle` has the
/// internal state (target lane, target speed, lane-change timer, no route) that
/// `use_idm_expert` gave the expert at t = 0. A tolerance of 1e-9 m would hide real
/// differences: a speed off by a factor 1 + 1e-12 moves the 0.5 s position by about 1e-11 m. At 15 Hz the 0.5 s samples fall halfway
/// between frames; both sides interpolate with the same arithmetic (s = 0.5 exactly).
#[test]
fn highway_expert_query_at_the_start_equals_the_expert_run() {
    let (_lock, env) = venv();
    let cases: [(&str, u32, &[u64]); 4] = [
        ("highway-fast-v0", 10, &[0, 1, 2, 3, 4]),
        ("highway-fast-v0", 15, &[0, 1]),
        ("merge-v0", 10, &[0]),
        ("roundabout-v0", 10, &[0]),
    ];
    for (env_id, f, seeds) in cases {
        for &seed in seeds {
            let cfg = HighwayConfig {
                env_id: env_id.into(),
                simulation_frequency: f,
                duration_s: 4.0,
                ..HighwayConfig::default()
            };
            let log = collect_demos(&env, &cfg, 1, seed).unwrap().remove(0);
            let states = Python::attach(|py| {
                let b = Bridge::make(py, &env, &cfg, seed).unwrap();
                b.use_idm_expert().unwrap();
                let w = b.expert_waypoints().unwrap();
                let s = b.expert_states(3.0, 0.5).unwrap();
                assert_eq!(
                    w.to_vec(),
                    s.iter().map(|s| s.pose.xy()).collect::<Vec<_>>()
                );
                s
            });
            assert_eq!(states.len(), 6);
            for (j, s) in states.iter().enumerate() {
                let t = (j as i64 + 1) * 500_000;
                assert_eq!(s.dt_us, t);
                let e = log.ego_pose_at(t).unwrap();
                assert!(
                    s.pose.x.to_bits() == e.x.to_bits() && s.pose.y.to_bits() == e.y.to_bits(),
                    "{env_id} @ {f} Hz seed {seed}, +{} s: query ({}, {}) vs expert ({}, {})",
                    t as f64 * 1e-6,
                    s.pose.x,
                    s.pose.y,
                    e.x,
                    e.y
                );
            }
        }
    }
}

/// (c) Plausibility: after a second of constant steering the ego is off its lane centre;
/// the expert queried there steers back, ending nearer a lane centre than the ego is now.
#[test]
fn highway_expert_query_from_a_perturbed_state_rejoins_a_lane() {
    let (_lock, env) = venv();
    let cfg = HighwayConfig::default();
    for seed in 0..3 {
        for steer in [0.03, -0.03] {
            let (now, plan) = Python::attach(|py| {
                let b = Bridge::make(py, &env, &cfg, seed).unwrap();
                let mut f = b.state(0).unwrap();
                for k in 1..=cfg.simulation_frequency as usize {
                    f = b.step(0.0, steer, cfg.frame_time_us(k)).unwrap();
                }
                (f, b.expert_states(3.0, 0.5).unwrap())
            });
            let end = plan.last().unwrap();
            println!(
                "seed {seed}, steer {steer}: lane offset {:.3} m, heading to lane {:.3} rad now; \
                 expert at +3 s: lane offset {:.3} m, heading {:.3} rad",
                now.lane_offset,
                now.pose.yaw - now.lane_heading,
                end.lane_offset,
                end.pose.yaw
            );
            assert!(
                !now.crashed && now.lane_offset.abs() > 1.0,
                "perturbation too small: {now:?}"
            );
            assert!(
                !end.crashed && end.lane_offset.abs() < 0.5 * now.lane_offset.abs(),
                "seed {seed}, steer {steer}: from offset {} the expert reaches {} at 3 s",
                now.lane_offset,
                end.lane_offset
            );
        }
    }
}

/// The queried expert keeps the expert run's target speed (the ego's speed at reset): after
/// 2 s of braking from 25 to 20 m/s, with no vehicle ahead in its lane within 100 m, it
/// speeds up again. (An `IDMVehicle` left to its default target speed, its current one,
/// would hold 20 m/s: this fails then.)
#[test]
fn highway_expert_query_keeps_the_expert_target_speed() {
    let (_lock, env) = venv();
    let cfg = HighwayConfig {
        vehicles_count: 2,
        ..HighwayConfig::default()
    };
    let mut free = 0;
    for seed in 0..6 {
        let (start, now, plan) = Python::attach(|py| {
            let b = Bridge::make(py, &env, &cfg, seed).unwrap();
            let start = b.state(0).unwrap();
            let mut f = start.clone();
            for k in 1..=2 * cfg.simulation_frequency as usize {
                f = b.step(-0.5, 0.0, cfg.frame_time_us(k)).unwrap();
            }
            (start, f, b.expert_states(3.0, 0.5).unwrap())
        });
        let gap = now
            .neighbours
            .iter()
            .filter(|n| (n.pose.y - now.pose.y).abs() < 2.0 && n.pose.x > now.pose.x)
            .map(|n| n.pose.x - now.pose.x)
            .fold(f64::INFINITY, f64::min);
        let end = plan.last().unwrap();
        println!(
            "seed {seed}: speed {:.2} m/s at reset, {:.2} now, gap ahead {gap:.0} m; expert at +3 s: {:.2} m/s",
            start.speed, now.speed, end.speed
        );
        assert!(
            now.speed < start.speed - 4.0,
            "seed {seed}: braking did not slow the ego: {now:?}"
        );
        if gap > 100.0 {
            free += 1;
            assert!(
                end.speed > now.speed + 2.0,
                "seed {seed}: from {} m/s on a free lane the expert reaches {} m/s at 3 s",
                now.speed,
                end.speed
            );
        }
    }
    assert!(free >= 2, "only {free} seeds with a free lane ahead");
}

/// Bad look-ahead arguments give an error naming the value; the environment is untouched.
#[test]
fn highway_expert_query_rejects_bad_arguments() {
    let (_lock, env) = venv();
    let cfg = small();
    Python::attach(|py| {
        let b = Bridge::make(py, &env, &cfg, 3).unwrap();
        let f0 = b.state(0).unwrap();
        let too_long = EXPERT_MAX_HORIZON_S + 1.0;
        for (h, e, want) in [
            (0.0, 0.5, "horizon_s must be > 0"),
            (3.0, 0.0, "every_s must be > 0"),
            (3.0, -0.5, "every_s must be > 0"),
            (f64::NAN, 0.5, "horizon_s must be a finite"),
            (3.0, f64::INFINITY, "every_s must be a finite"),
            (3.0, 0.7, "whole multiple of every_s (0.7 s)"),
            (
                0.5,
                1.0,
                "every_s (1.0 s) must not exceed horizon_s (0.5 s)",
            ),
            (too_long, 0.5, "horizon_s must be at most 60.0 s, got 61.0"),
        ] {
            let err = b.expert_plan(h, e).unwrap_err().to_string();
            assert!(
                err.contains("expert_plan") && err.contains(want),
                "({h}, {e}): {err}"
            );
        }
        assert_eq!(frame_bits(&b.state(0).unwrap()), frame_bits(&f0));
        // Other spacings work: 0.1 s over 1 s is 10 samples.
        assert_eq!(b.expert_plan(1.0, 0.1).unwrap().len(), 10);
    });
}

/// The cost of one 3 s query (6 samples) on highway-fast-v0 at 10 Hz, 20 vehicles: the
/// median over 50 queries from states along a drive, of the fast query (`expert_plan`) and
/// of the reference one (`expert_plan_reference`, whole-environment copy and `env.step`)
/// at the same states, alternating (printed, not asserted).
#[test]
fn highway_expert_query_cost() {
    let (_lock, env) = venv();
    let cfg = HighwayConfig::default();
    let (mut fast, mut full) = Python::attach(|py| {
        let b = Bridge::make(py, &env, &cfg, 0).unwrap();
        let (mut fast, mut full) = (Vec::new(), Vec::new());
        let mut k = 0;
        while fast.len() < 50 {
            let start = std::time::Instant::now();
            let w = b.expert_waypoints().unwrap();
            fast.push(start.elapsed().as_secs_f64() * 1e3);
            assert!(w.iter().flatten().all(|v| v.is_finite()));
            let start = std::time::Instant::now();
            b.call("expert_plan_reference", (b.handle(), 3.0, 0.5))
                .unwrap();
            full.push(start.elapsed().as_secs_f64() * 1e3);
            for _ in 0..3 {
                k += 1;
                if b.step(0.1, 0.0, cfg.frame_time_us(k)).unwrap().crashed {
                    b.reset(0).unwrap();
                    k = 0;
                }
            }
        }
        (fast, full)
    });
    for (name, ms) in [("fast", &mut fast), ("reference", &mut full)] {
        ms.sort_by(f64::total_cmp);
        println!(
            "expert query ({name}; 3 s, 6 samples), highway-fast-v0 @ 10 Hz, 20 vehicles: median {:.1} ms over {} queries \
             (min {:.1}, max {:.1})",
            (ms[24] + ms[25]) / 2.0,
            ms.len(),
            ms[0],
            ms[ms.len() - 1]
        );
        assert!(ms.iter().all(|m| m.is_finite() && *m > 0.0));
    }
}

/// DAgger on highway-env: iteration 1 rolls the behaviour-cloned planner out in highway-env
/// (2 episodes of 4 s after demonstrations of 7 s, seeds demo_seed + 5000 + k), labels every replan with the IDM expert,
/// and the aggregate grows by exactly those replans (mirrored); the same seed repeats the
/// weights bytes, another seed does not.
#[test]
fn highway_dagger_grows_by_the_recorded_replans_and_repeats_for_a_seed() {
    use sim_eval::learn::onpolicy::{DaggerWorlds, HighwayWorlds, dagger_samples_in};
    use sim_eval::learn::train::{DataSpec, TrainMode, TrainSpec, train, train_with_worlds};
    use sim_eval::observation::scene::InputSet;
    use sim_eval::sim::rollout::ExpertMix;
    let (_lock, env) = venv();
    let cfg = HighwayConfig {
        duration_s: 4.0,
        ..small()
    };
    // Demonstrations long enough for windows (2 s history + 3 s future); short rollouts.
    let demo_cfg = HighwayConfig {
        duration_s: 7.0,
        ..small()
    };
    let demos = collect_demos(&env, &demo_cfg, 2, 10).unwrap();
    let spec = TrainSpec {
        mode: TrainMode::Dagger,
        epochs: 2,
        hidden: vec![16],
        inputs: InputSet::parse("ego,route,agents,drivable").unwrap(),
        dagger_iterations: 1,
        ..TrainSpec::default()
    };
    let worlds = HighwayWorlds::new(
        &spec,
        env.clone(),
        cfg.clone(),
        ControllerParams::default(),
        10,
        2,
    )
    .unwrap();
    assert_eq!((worlds.seed(0), worlds.seed(1)), (5010, 5011));
    let data = DataSpec {
        version: "highway-env".into(),
        train_scenes: demos.iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    };
    let (a, report) = train_with_worlds(&spec, &demos, data.clone(), None, Some(&worlds)).unwrap();
    let sizes = report.dataset_sizes();
    let f = &report.fits[1];
    assert_eq!(
        (f.iteration, f.episodes, f.beta),
        (1, 2, Some(spec.dagger_beta0))
    );
    assert!(f.new_samples > 0);
    assert_eq!(
        sizes,
        vec![sizes[0], sizes[0] + 2 * f.new_samples],
        "mirrored"
    );

    // The rollouts of iteration 1 from the behaviour-cloned fit (the same fit as DAgger's
    // iteration 0): one sample per recorded replan, each with the expert's label.
    let bc = train(
        &TrainSpec {
            mode: TrainMode::Bc,
            ..spec.clone()
        },
        &demos,
        data.clone(),
        None,
    )
    .unwrap();
    let (samples, episodes) = dagger_samples_in(&spec, &worlds, &bc.planner, 1).unwrap();
    let mix = ExpertMix {
        label: true,
        beta: spec.dagger_beta0,
        seed: spec.seed + 1,
    };
    let mut replans = 0;
    for k in 0..worlds.episodes() {
        let (name, trace) = worlds.rollout(k, 1, &bc.planner, mix).unwrap();
        assert_eq!(name, format!("highway-highway-fast-v0-seed{}", 5010 + k));
        assert!(
            trace
                .replans
                .iter()
                .all(|r| r.obs.is_some() && r.label.is_some())
        );
        // 4 s at 2 Hz unless it crashed.
        assert!(
            (1..=8).contains(&trace.replans.len()),
            "{}",
            trace.replans.len()
        );
        replans += trace.replans.len();
    }
    assert_eq!((samples.len(), episodes), (replans, 2));
    assert_eq!(f.new_samples, replans);

    let (b, _) = train_with_worlds(&spec, &demos, data.clone(), None, Some(&worlds)).unwrap();
    assert!(a.weights == b.weights, "same seed, other weights");
    let other = TrainSpec {
        seed: 1,
        ..spec.clone()
    };
    let w1 = HighwayWorlds::new(
        &other,
        env.clone(),
        cfg.clone(),
        ControllerParams::default(),
        10,
        2,
    )
    .unwrap();
    let (c, _) = train_with_worlds(&other, &demos, data, None, Some(&w1)).unwrap();
    assert!(a.weights != c.weights);

    // The settings that decide the rollouts are in the cache key.
    let longer = HighwayWorlds::new(
        &spec,
        env.clone(),
        HighwayConfig {
            duration_s: 5.0,
            ..cfg.clone()
        },
        ControllerParams::default(),
        10,
        2,
    )
    .unwrap();
    assert_ne!(worlds.key(), longer.key());
    // A rollout seed that is an evaluation seed is refused, naming it.
    let clash = HighwayWorlds::new(
        &spec,
        env,
        HighwayConfig {
            seeds: vec![5011],
            ..cfg
        },
        ControllerParams::default(),
        10,
        2,
    );
    let e = clash
        .err()
        .expect("seed 5011 is an evaluation seed")
        .to_string();
    assert!(e.contains("5011"), "{e}");
}
