//! The closed loop's fast paths against their slow references, on every nuScenes mini scene
//! (`NUSCENES_DATAROOT`): the culled agent boxes of a step against every box
//! ([`agents_near_pose`] vs [`agents_at`]), and the indexed `agents_near` of the observation
//! against a scan over every agent (and its nearest-k query against a sorted scan), and the
//! lockstep batched rollout (one batched MLP forward
//! per replan across episodes) against one episode at a time.

mod common;

use sim_eval::data::nuscenes::{LoadOptions, load_nuscenes};
use sim_eval::data::types::{DrivingLog, Pose2};
use sim_eval::learn::mlp_fast::init_layers;
use sim_eval::learn::model::ModelConfig;
use sim_eval::observation::scene::{AGENT_RADIUS_M, AgentState, agent_state};
use sim_eval::observation::{Frame, InputSet, N_OUT, Normalizer, ObsSpec};
use sim_eval::observation::{LogScene, SceneSource};
use sim_eval::planner::encoding::Encoding;
use sim_eval::planner::learned::{InferenceMlp, LearnedPlanner};
use sim_eval::sim::dynamics::DynamicsKind;
use sim_eval::sim::log_replay::{
    LoopConfig, NearScratch, agents_at, agents_near_pose, agents_near_pose_into, drive_log,
    drive_logs, episode_starts, geometric_contacts,
};
use sim_eval::sim::rollout::NoiseConfig;

fn mini() -> Vec<DrivingLog> {
    load_nuscenes(
        &common::dataroot(),
        &LoadOptions {
            version: "v1.0-mini".into(),
            scenes: None,
            load_maps: false,
        },
    )
    .expect("load v1.0-mini")
}

/// Query times every 0.1 s plus 37 ms (off the annotation times), over each log's span.
fn times(log: &DrivingLog) -> impl Iterator<Item = i64> {
    let (t0, t1) = log.time_span();
    (0..)
        .map(move |k| t0 + 37_000 + k * 100_000)
        .take_while(move |&t| t <= t1)
}

#[test]
fn culled_agent_boxes_give_the_same_contacts_as_every_box() {
    let logs = mini();
    assert_eq!(logs.len(), 10);
    let (mut queries, mut with_contacts) = (0usize, 0usize);
    for log in &logs {
        let scene = LogScene::new(log);
        let (mut scratch, mut kept) = (NearScratch::default(), Vec::new());
        for t in times(log) {
            let all = agents_at(log, t);
            // Poses on and next to every agent (so that contacts happen), and the log ego's.
            let mut poses: Vec<Pose2> = vec![log.pose_clamped(t)];
            for a in &all {
                for (dx, dy, dyaw) in [(0.0, 0.0, 0.3), (2.5, 1.0, 1.2), (-3.9, -1.7, 0.0)] {
                    poses.push(Pose2::new(a.pose.x + dx, a.pose.y + dy, a.pose.yaw + dyaw));
                }
            }
            for pose in &poses {
                let near = agents_near_pose(&scene, t, pose);
                // With the cache kept across queries (times in order, poses jumping between
                // agents and back to the ego): the same boxes.
                agents_near_pose_into(&scene, t, pose, &mut scratch, &mut kept);
                assert_eq!(kept, near, "{} at t = {t}, pose {pose:?}, cached", log.name);
                // The culled boxes are boxes of `agents_at`, ids ascending.
                assert!(near.windows(2).all(|w| w[0].id < w[1].id));
                for b in &near {
                    assert!(
                        all.contains(b),
                        "{} at {t}: {b:?} not in agents_at",
                        log.name
                    );
                }
                let fast = geometric_contacts(pose, &near);
                let slow = geometric_contacts(pose, &all);
                assert_eq!(fast, slow, "{} at t = {t}, pose {pose:?}", log.name);
                queries += 1;
                with_contacts += usize::from(!slow.is_empty());
            }
        }
    }
    assert!(queries > 10_000, "{queries} queries");
    assert!(
        with_contacts > queries / 4,
        "{with_contacts} of {queries} with contacts"
    );
}

#[test]
fn indexed_agents_near_equals_a_scan_over_every_agent() {
    let logs = mini();
    let mut found = 0usize;
    for log in &logs {
        let scene = LogScene::new(log);
        for t in times(log).step_by(2) {
            let at = log.pose_clamped(t).xy();
            for radius in [AGENT_RADIUS_M, 10.0] {
                let mut fast = Vec::new();
                assert!(scene.agents_near(t, at, radius, &mut fast));
                let slow: Vec<_> = log
                    .agents
                    .iter()
                    .filter(|a| a.class.is_collision_partner())
                    .filter_map(|a| agent_state(a, a.size[1], a.size[0], t))
                    .filter(|s| (s.pose.x - at[0]).hypot(s.pose.y - at[1]) <= radius)
                    .collect();
                assert_eq!(fast, slow, "{} at t = {t}, radius {radius}", log.name);
                found += fast.len();
            }
        }
    }
    assert!(found > 1000, "only {found} agents found in all");
}

/// The observation's nearest-k query (agent boxes per 0.5 s, exact poses in order of box
/// distance, velocities for the k kept) against a scan over every agent, stably sorted by
/// squared distance: the same agents in the same order, bit for bit. Queries at times off
/// and on the annotation times and outside the log, from the log ego and from next to
/// agents (where ties and near-ties of distance happen).
#[test]
fn nearest_agents_equal_a_sorted_scan_over_every_agent() {
    let logs = mini();
    let (mut queries, mut full) = (0usize, 0usize);
    for log in &logs {
        let scene = LogScene::new(log);
        let (first, last) = log.time_span();
        let annotation_times = log
            .agents
            .iter()
            .flat_map(|a| a.poses.iter().map(|p| p.t_us));
        let ts: Vec<i64> = times(log)
            .step_by(3)
            .chain(annotation_times.step_by(97))
            .chain([
                first - 700_000,
                first,
                last,
                last + 300_000,
                last + 2_000_000,
            ])
            .collect();
        for t in ts {
            let scan: Vec<_> = log
                .agents
                .iter()
                .filter(|a| a.class.is_collision_partner())
                .filter_map(|a| agent_state(a, a.size[1], a.size[0], t))
                .collect();
            let mut ats = vec![log.pose_clamped(t).xy()];
            ats.extend(
                scan.iter()
                    .take(6)
                    .map(|a| [a.pose.x + 3.0, a.pose.y - 1.5]),
            );
            for at in ats {
                for (radius, k) in [(AGENT_RADIUS_M, 8), (AGENT_RADIUS_M, 1), (10.0, 3)] {
                    let d2 =
                        |a: &AgentState| (a.pose.x - at[0]).powi(2) + (a.pose.y - at[1]).powi(2);
                    let mut want: Vec<AgentState> = scan
                        .iter()
                        .filter(|s| (s.pose.x - at[0]).hypot(s.pose.y - at[1]) <= radius)
                        .copied()
                        .collect();
                    want.sort_by(|a, b| d2(a).total_cmp(&d2(b)));
                    want.truncate(k);
                    let mut got = Vec::new();
                    assert!(scene.nearest_agents(t, at, radius, k, &mut got));
                    assert_eq!(
                        got, want,
                        "{} at t = {t}, {at:?}, radius {radius}, k {k}",
                        log.name
                    );
                    queries += 1;
                    full += usize::from(got.len() == k);
                }
            }
        }
    }
    assert!(queries > 5000, "{queries} queries");
    assert!(
        full > queries / 3,
        "{full} of {queries} queries found k agents"
    );
}

/// A planner of the shipped shape reading every input group (untrained weights: what is
/// compared is the arithmetic, not the plans' quality), and a small ego-only one whose
/// widths are not multiples of the kernel's column block.
fn planners() -> Vec<LearnedPlanner> {
    [
        (InputSet::all(), vec![256, 256]),
        (InputSet::ego(), vec![20, 7]),
    ]
    .into_iter()
    .enumerate()
    .map(|(k, (inputs, hidden))| {
        let n_in = inputs.n_features();
        let cfg = ModelConfig {
            n_in,
            hidden,
            n_out: N_OUT,
        };
        LearnedPlanner::new(
            format!("untrained {k}"),
            Encoding::ResidualChain,
            ObsSpec {
                frame: Frame::Ego,
                inputs,
            },
            Normalizer {
                mean: vec![0.1; n_in],
                std: vec![2.0; n_in],
            },
            InferenceMlp {
                layers: init_layers(&cfg, 3 + k as u64),
            },
        )
        .expect("planner")
    })
    .collect()
}

#[test]
fn lockstep_batched_rollouts_equal_one_episode_at_a_time_bit_for_bit() {
    let logs = load_nuscenes(
        &common::dataroot(),
        &LoadOptions {
            version: "v1.0-mini".into(),
            scenes: Some(vec![
                "scene-0103".into(),
                "scene-0916".into(),
                "scene-0553".into(),
            ]),
            load_maps: true,
        },
    )
    .expect("load mini scenes with maps");
    let scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let episodes: Vec<(&LogScene, i64)> = scenes
        .iter()
        .flat_map(|s| {
            episode_starts(s.log, 8.0, 2.0, Some(4))
                .into_iter()
                .map(move |t0| (s, t0))
        })
        .collect();
    assert!(episodes.len() >= 8, "{} episodes", episodes.len());
    // Perturbed starts, actuation noise and the open-loop counterpart: every per-episode
    // stream must stay the episode's own inside a batch.
    let cfg = LoopConfig {
        lateral_m: 1.0,
        heading_rad: 0.1,
        noise: NoiseConfig {
            accel_std: 0.3,
            steer_std: 0.02,
            seed: 5,
        },
        open_loop: true,
        ..LoopConfig::unperturbed(8.0, DynamicsKind::Kinematic)
    };
    for p in planners() {
        let batched = drive_logs(&episodes, &p, &cfg).expect("batched");
        assert_eq!(batched.len(), episodes.len());
        for (&(scene, t0), b) in episodes.iter().zip(&batched) {
            let one = drive_log(scene, t0, &p, &cfg).expect("one episode");
            // Debug prints every float's shortest round-trip form (and -0.0 apart from 0.0).
            assert_eq!(
                format!("{one:?}"),
                format!("{b:?}"),
                "{} from {t0}, {}",
                scene.log.name,
                p.label
            );
        }
    }
}

/// rapier2d with agent culling (only the agents that can reach the ego this step are rapier
/// bodies) against the full world (every box a body), on every mini scene: from the log's
/// ego state every 4 s, 8 s (80 steps) with every collision partner of the log, under the
/// log's own accel and steer and under the log's plus 2 m/s² and a weave (so that the ego
/// runs into traffic). The states must agree bit for bit and the contacts exactly.
#[test]
fn culled_rapier_world_equals_the_full_world_on_mini() {
    use sim_eval::sim::dynamics::{Actuation, Dynamics, Limits, RapierDynamics, RapierParams};
    use sim_eval::sim::log_replay::log_vehicle_state;

    let logs = mini();
    let limits = Limits::default();
    let (mut steps, mut contact_steps, mut bodies_full, mut bodies_culled) = (0, 0, 0, 0);
    let mut fallbacks = 0;
    for log in &logs {
        let (t0, t1) = log.time_span();
        for start in (0..)
            .map(|k| t0 + k * 4_000_000)
            .take_while(|t| t + 8_000_000 <= t1)
        {
            for push in [false, true] {
                let run = |cull: bool| {
                    let params = RapierParams {
                        cull_agents: cull,
                        ..Default::default()
                    };
                    let mut r = RapierDynamics::with_params(limits, params);
                    r.reset(log_vehicle_state(log, start, &limits).unwrap());
                    let mut out = Vec::new();
                    let mut bodies = 0;
                    for k in 1..=80i64 {
                        let t = start + k * 100_000;
                        let s = log_vehicle_state(log, t, &limits).unwrap();
                        let mut cmd = Actuation {
                            accel: s.accel,
                            steer: s.steer,
                        };
                        if push {
                            cmd.accel += 2.0;
                            cmd.steer += 0.2 * (k as f64 * 0.15).sin();
                        }
                        let o = r.step(cmd, 0.1, &agents_at(log, t));
                        bodies += r.num_agent_bodies();
                        let s = o.state;
                        out.push((
                            [s.pose.x, s.pose.y, s.pose.yaw, s.speed, s.yaw_rate].map(f64::to_bits),
                            o.contacts,
                        ));
                    }
                    (out, bodies, r.fallback_steps())
                };
                let (full, bf, _) = run(false);
                let (culled, bc, fb) = run(true);
                for (k, (f, c)) in full.iter().zip(&culled).enumerate() {
                    assert_eq!(
                        f,
                        c,
                        "{} from {start} (push {push}), step {}",
                        log.name,
                        k + 1
                    );
                }
                steps += full.len();
                contact_steps += full.iter().filter(|(_, c)| !c.is_empty()).count();
                bodies_full += bf;
                bodies_culled += bc;
                fallbacks += fb;
            }
        }
    }
    println!(
        "{steps} steps, {contact_steps} with contacts; agent bodies per step: full {:.1}, culled {:.2}; fallback steps {fallbacks}",
        bodies_full as f64 / steps as f64,
        bodies_culled as f64 / steps as f64
    );
    assert!(steps >= 1000, "{steps}");
    assert!(
        contact_steps >= 10,
        "the runs should touch agents: {contact_steps}"
    );
    assert!(
        bodies_culled * 5 < bodies_full,
        "culling keeps most agents out"
    );
}
