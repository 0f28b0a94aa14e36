//! Causality of every planner input path: an observation at time t reads nothing after t
//! (except the driving command, which the nuScenes protocol takes from the reference's own
//! pose 3 s ahead). Each test changes the future and asserts the history-derived features are
//! bit-for-bit unchanged.

mod common;
use common::dataroot;

use sim_eval::data::types::{DrivingLog, Pose2};
use sim_eval::data::{LoadOptions, load_nuscenes};
use sim_eval::observation::{
    Actor, Frame, InputSet, LogScene, NoScene, ObsSpec, Observation, PoseHistory, SampledHistory,
    WindowOptions, build_windows, ego_window, observe,
};
use sim_eval::planner::ConstantVelocity;
use sim_eval::sim::control::Controller;
use sim_eval::sim::dynamics::{DynamicsKind, Limits};
use sim_eval::sim::log_replay::{LogReplay, LoopConfig, OpenLoopReplay};
use sim_eval::sim::rollout::{NoProbe, RolloutOptions, rollout};
use sim_eval::sim::world::World;

fn scene(name: &str) -> DrivingLog {
    load_nuscenes(
        &dataroot(),
        &LoadOptions {
            version: "v1.0-mini".into(),
            scenes: Some(vec![name.into()]),
            load_maps: true,
        },
    )
    .unwrap()
    .remove(0)
}

/// `log` with every ego pose and every agent pose after `t` moved far away.
fn change_after(log: &DrivingLog, t: i64) -> DrivingLog {
    let mut out = log.clone();
    for e in out.ego.iter_mut().filter(|e| e.t_us > t) {
        e.pose = Pose2::new(e.pose.x + 37.0, e.pose.y - 11.0, e.pose.yaw + 0.7);
        e.speed += 3.0;
    }
    for a in out.agents.iter_mut() {
        for p in a.poses.iter_mut().filter(|p| p.t_us > t) {
            p.pose = Pose2::new(p.pose.x - 23.0, p.pose.y + 5.0, p.pose.yaw - 0.4);
        }
    }
    out
}

/// Every input group, scene-aware ones included.
fn all_inputs() -> ObsSpec {
    ObsSpec {
        frame: Frame::Ego,
        inputs: InputSet::all(),
    }
}

/// Every feature but the command and the route (the route is the log's whole path on
/// nuScenes, given by the source), bit for bit: the ego group, the agents and the rays.
fn assert_same_history_features(a: &Observation, b: &Observation, what: &str) {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let agents = |o: &Observation| o.scene.agents.map(|a| bits(a.as_flattened()));
    assert_eq!(agents(a), agents(b), "{what}: agents");
    let rays = |o: &Observation| o.scene.rays.map(|r| bits(&r));
    assert_eq!(rays(a), rays(b), "{what}: rays");
    assert_eq!(a.t_us, b.t_us);
    let (x, y) = (&a.input, &b.input);
    for (p, q) in x.past.iter().zip(&y.past) {
        assert_eq!(p[0].to_bits(), q[0].to_bits(), "{what}: past x");
        assert_eq!(p[1].to_bits(), q[1].to_bits(), "{what}: past y");
    }
    for (u, v, name) in [
        (x.speed, y.speed, "speed"),
        (x.accel, y.accel, "accel"),
        (x.yaw_rate, y.yaw_rate, "yaw rate"),
        (x.heading, y.heading, "heading"),
    ] {
        assert_eq!(u.to_bits(), v.to_bits(), "{what}: {name}");
    }
    assert_eq!(a.origin, b.origin, "{what}: origin");
}

#[test]
fn ego_windows_ignore_the_future() {
    let log = scene("scene-0103");
    let mut checked = 0;
    let mut with_agents = 0;
    for &k in &log.keyframes {
        let t = log.ego[k].t_us;
        let changed = change_after(&log, t);
        let (Some(a), Some(b)) = (
            ego_window(&log, t, all_inputs(), &LogScene::new(&log)),
            ego_window(&changed, t, all_inputs(), &LogScene::new(&changed)),
        ) else {
            continue;
        };
        assert_same_history_features(&a.obs, &b.obs, "ego window");
        with_agents += a.obs.scene.agents.unwrap().iter().any(|s| s[8] == 1.0) as usize;
        assert_ne!(a.future, b.future, "the labels do see the future");
        checked += 1;
    }
    assert!(checked > 20, "{checked} windows checked");
    assert!(with_agents > 20, "only {with_agents} windows see an agent");
}

#[test]
fn agent_windows_ignore_the_future() {
    let log = scene("scene-0061");
    let opts = WindowOptions {
        agent_vehicles: true,
        ..WindowOptions::default()
    };
    let windows = build_windows(std::slice::from_ref(&log), &opts).unwrap();
    let agents: Vec<_> = windows
        .iter()
        .filter(|w| matches!(w.actor, Actor::Agent(_)))
        .collect();
    assert!(agents.len() > 20, "{} agent windows", agents.len());
    for w in agents.iter().take(60) {
        let t = w.t0_us();
        let changed = build_windows(&[change_after(&log, t)], &opts).unwrap();
        let twin = changed
            .iter()
            .find(|c| c.actor == w.actor && c.t0_us() == t)
            .expect("the same agent window after changing the future");
        assert_same_history_features(&w.obs, &twin.obs, "agent window");
    }
}

/// The observation a world builds now (as the rollout does at a replan), every group.
fn world_observation(world: &dyn World) -> Observation {
    observe(
        all_inputs(),
        world.now(),
        world.ego().pose,
        world.history(),
        world.command(),
        world.scene(),
    )
    .expect("the history covers the observation")
}

#[test]
fn the_open_loop_counterpart_ignores_the_future() {
    let log = scene("scene-0916");
    let t0 = log.ego[log.keyframes[6]].t_us;
    let mut checked = 0;
    for replan in 0..8 {
        let t = t0 + replan * 500_000;
        let changed = change_after(&log, t);
        let mut obs = Vec::new();
        for l in [&log, &changed] {
            let scene = LogScene::new(l);
            let mut w =
                OpenLoopReplay::new(&scene, t, 1, DynamicsKind::Kinematic, Limits::default())
                    .unwrap();
            w.begin_replan().unwrap();
            obs.push(world_observation(&w));
        }
        assert_same_history_features(&obs[0], &obs[1], "open-loop counterpart");
        checked += 1;
    }
    assert_eq!(checked, 8);
}

#[test]
fn the_closed_loop_ignores_the_future_beyond_its_commands() {
    // The closed loop at t1 depends on the log before t1 and on the commands of the replans
    // before t1, which read the log up to t1 + 3 s: change the log after that.
    let log = scene("scene-0103");
    let t0 = log.ego[log.keyframes[5]].t_us;
    let t1 = t0 + 4_000_000;
    let changed = change_after(&log, t1 + 3_000_000);
    let cfg = LoopConfig {
        lateral_m: 0.8,
        heading_rad: 0.05,
        ..LoopConfig::unperturbed(4.0, DynamicsKind::Kinematic)
    };
    let planner = ConstantVelocity { frame: Frame::Ego };
    let controller = Controller::new(cfg.controller);
    let mut traces = Vec::new();
    let mut finals = Vec::new();
    for l in [&log, &changed] {
        let scene = LogScene::new(l);
        let mut w = LogReplay::new(&scene, t0, &cfg).unwrap();
        let tr = rollout(
            &mut w,
            &planner,
            &controller,
            &RolloutOptions::default(),
            &mut NoProbe,
        )
        .unwrap();
        finals.push(world_observation(&w));
        traces.push(tr);
    }
    assert_eq!(traces[0].replans, traces[1].replans);
    for (a, b) in traces[0].steps.iter().zip(&traces[1].steps) {
        assert_eq!(a.sim, b.sim);
    }
    assert_same_history_features(&finals[0], &finals[1], "closed loop");
}

#[test]
fn observe_on_a_simulated_history_ignores_samples_after_t() {
    // The highway-env world and the closed loop hand `observe` their own sampled history.
    let h: Vec<(i64, Pose2)> = (-40..=40)
        .map(|k| {
            let s = k as f64 * 0.1;
            (k * 100_000, Pose2::new(20.0 * s, 0.3 * s * s, 0.03 * s))
        })
        .collect();
    let t = 1_000_000;
    let mut changed = h.clone();
    for s in changed.iter_mut().filter(|s| s.0 > t) {
        s.1 = Pose2::new(-s.1.x, s.1.y + 9.0, s.1.yaw - 2.0);
    }
    let cmd = sim_eval::observation::Command::Forward;
    let origin = SampledHistory(&h).pose_known_at(t, t).unwrap();
    let spec = ObsSpec::default();
    let a = observe(spec, t, origin, &SampledHistory(&h[..]), cmd, &NoScene).unwrap();
    let b = observe(
        spec,
        t,
        origin,
        &SampledHistory(&changed[..]),
        cmd,
        &NoScene,
    )
    .unwrap();
    assert_same_history_features(&a, &b, "sampled history");
}

/// Training and simulation compute inputs with the same function: at a keyframe, the
/// training window's features (every group) equal the features the open-loop counterpart and
/// the unperturbed closed loop build at their first replan.
#[test]
fn training_windows_and_the_loops_see_the_same_features() {
    let log = scene("scene-0103");
    let scene = LogScene::new(&log);
    let inputs = InputSet::all();
    let mut checked = 0;
    for &k in log.keyframes.iter().skip(4).step_by(3) {
        let t = log.ego[k].t_us;
        let Some(w) = ego_window(&log, t, all_inputs(), &scene) else {
            continue;
        };
        let want = w.obs.features(inputs);
        let mut ol =
            OpenLoopReplay::new(&scene, t, 1, DynamicsKind::Kinematic, Limits::default()).unwrap();
        ol.begin_replan().unwrap();
        let cfg = LoopConfig::unperturbed(1.0, DynamicsKind::Kinematic);
        let Ok(cl) = LogReplay::new(&scene, t, &cfg) else {
            continue;
        };
        for (what, got) in [
            ("open-loop counterpart", world_observation(&ol)),
            ("closed loop", world_observation(&cl)),
        ] {
            let got = got.features(inputs);
            let names = inputs.feature_names();
            for (i, (a, b)) in want.iter().zip(&got).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + a.abs()) || (a.is_nan() && b.is_nan()),
                    "{what} at t = {t}: feature {} is {b}, the training window has {a}",
                    names[i]
                );
            }
        }
        checked += 1;
    }
    assert!(checked >= 5, "{checked} keyframes checked");
}
