//! The scene-aware input groups on hand-made scenes, one per source, against values computed
//! by hand: a straight route 1.5 m to the left of the ego, one agent 10 m ahead, a corridor
//! 3.5 m wide. The highway-env closed loop's own agents (from its frames) are tested beside
//! it in `sim::highway::episode`.

use std::sync::Arc;

use sim_eval::data::types::{
    AgentClass, AgentPose, AgentTrack, DrivingLog, LogSource, Pose2, derive_ego_states,
};
use sim_eval::map::DrivableArea;
use sim_eval::map::lanes::{Lane, LaneMap, RoadLine};
use sim_eval::observation::scene::{N_RAYS, RAY_MAX_M, ROUTE_POINTS, ROUTE_SPACING_M};
use sim_eval::observation::{
    Command, Frame, InputSet, LogScene, ObsSpec, Observation, SceneSource, observe,
};
use sim_eval::sim::highway::demos::highway_lane_map;

const SPEED: f64 = 5.0;

/// An ego driving along x at 5 m/s for 20 s (10 Hz), laterally at `y(t)` (seconds).
fn log_along(source: LogSource, y: impl Fn(f64) -> f64) -> DrivingLog {
    let samples: Vec<(i64, Pose2)> = (0..=200)
        .map(|k| {
            let t = k as f64 * 0.1;
            let dy = (y(t + 0.05) - y(t - 0.05)) / 0.1;
            (
                k * 100_000,
                Pose2::new(SPEED * t, y(t), (dy / SPEED).atan()),
            )
        })
        .collect();
    let ego = derive_ego_states(&samples);
    DrivingLog {
        name: format!("hand-made-{source:?}"),
        token: "hand-made".into(),
        location: "test".into(),
        keyframes: (0..ego.len()).step_by(5).collect(),
        ego,
        agents: Vec::new(),
        map: None,
        lanes: None,
        source,
    }
}

/// A vehicle 10 m ahead of the log's ego at every 2 Hz annotation, 4.5 m × 1.9 m.
fn lead_vehicle(log: &DrivingLog) -> AgentTrack {
    AgentTrack {
        id: "lead".into(),
        category: "vehicle.car".into(),
        class: AgentClass::Vehicle,
        size: [1.9, 4.5, 1.6],
        poses: log
            .keyframes
            .iter()
            .map(|&k| {
                let e = log.ego[k].pose;
                AgentPose {
                    t_us: log.ego[k].t_us,
                    pose: Pose2::new(e.x + 10.0, e.y, e.yaw),
                }
            })
            .collect(),
    }
}

/// The observation of `inputs` at `t` for an ego at `pose` (its history: the log's own).
fn observe_at(log: &DrivingLog, inputs: &str, t: i64, pose: Pose2) -> Observation {
    let scene = LogScene::new(log);
    let spec = ObsSpec {
        frame: Frame::Ego,
        inputs: InputSet::parse(inputs).unwrap(),
    };
    scene.check(spec.inputs, t).unwrap();
    observe(spec, t, pose, log, Command::Forward, &scene).expect("observation")
}

const T: i64 = 8_000_000;

fn ego_at_t(y: f64) -> Pose2 {
    Pose2::new(SPEED * T as f64 * 1e-6, y, 0.0)
}

fn assert_route_1_5m_left(log: &DrivingLog, ego_y: f64) {
    let obs = observe_at(log, "route", T, ego_at_t(ego_y));
    let r = obs.scene.route.expect("route group");
    for (k, p) in r.iter().enumerate() {
        let want = [ROUTE_SPACING_M * (k + 1) as f64, 1.5];
        assert!(
            (p[0] - want[0]).abs() < 1e-9 && (p[1] - want[1]).abs() < 1e-9,
            "route point {k}: {p:?}, want {want:?}"
        );
    }
    assert_eq!(r.len(), ROUTE_POINTS);
}

fn assert_one_agent_10m_ahead(log: &DrivingLog) {
    let obs = observe_at(log, "agents", T, ego_at_t(log.pose_clamped(T).y));
    let a = obs.scene.agents.expect("agents group");
    let want = [10.0, 0.0, 1.0, 0.0, SPEED, 0.0, 4.5, 1.9, 1.0];
    for (got, w) in a[0].iter().zip(want) {
        assert!((got - w).abs() < 1e-9, "agent 0: {:?}, want {want:?}", a[0]);
    }
    assert!(a[1..].iter().flatten().all(|v| *v == 0.0), "padding: {a:?}");
}

/// Rays from the corridor's centre line: 1.75 m to either side, 1.75·√2 on the diagonals
/// ahead, capped straight ahead and behind. `tol`: the source's precision.
fn assert_corridor_3_5m(log: &DrivingLog, tol: f64) {
    let obs = observe_at(log, "drivable", T, ego_at_t(0.0));
    let rays = obs.scene.rays.expect("drivable group");
    let diag = 1.75 * std::f64::consts::SQRT_2;
    let want = |k: usize| match k {
        0 | 8 => RAY_MAX_M,
        4 | 12 => 1.75,
        2 | 6 | 10 | 14 => diag,
        _ => {
            let a = std::f64::consts::TAU * k as f64 / N_RAYS as f64;
            (1.75 / a.sin().abs()).min(RAY_MAX_M)
        }
    };
    for (k, r) in rays.iter().enumerate() {
        assert!((r - want(k)).abs() < tol, "ray {k}: {r}, want {}", want(k));
    }
    // Off the corridor (2.75 m to the right), the left ray is negative: 1 m to re-enter.
    let off = observe_at(log, "drivable", T, ego_at_t(-2.75));
    let left = off.scene.rays.unwrap()[4];
    assert!((left + 1.0).abs() < tol, "off-road left ray {left}");
}

fn corridor_polygon() -> DrivableArea {
    let ring = vec![
        [-100.0, -1.75],
        [300.0, -1.75],
        [300.0, 1.75],
        [-100.0, 1.75],
    ];
    DrivableArea::from_polygons(vec![vec![ring]], "corridor").unwrap()
}

fn lane(y: f64, width: f64) -> Lane {
    Lane {
        id: format!("lane-{y}"),
        kind: "LANE_SURFACE_STREET".into(),
        centreline: (0..=30).map(|i| [-100.0 + 13.0 * i as f64, y]).collect(),
        width: Some(width),
    }
}

#[test]
fn nuscenes_groups_on_a_hand_made_scene() {
    // The route is the log's own path: the ego is 1.5 m to its right.
    let mut log = log_along(LogSource::Nuscenes, |_| 0.0);
    log.agents = vec![lead_vehicle(&log)];
    log.map = Some(Arc::new(corridor_polygon()));
    assert_route_1_5m_left(&log, -1.5);
    assert_one_agent_10m_ahead(&log);
    assert_corridor_3_5m(&log, 1e-9);
}

#[test]
fn scenarionet_groups_on_a_hand_made_scene() {
    // The log drives 0.4 m left of the lane's centre line; the route is the lane's centre
    // line, not the log's path: 1.5 m left of an ego at y = −1.5.
    let mut log = log_along(LogSource::ScenarioNet, |_| 0.4);
    log.agents = vec![lead_vehicle(&log)];
    log.lanes = Some(Arc::new(
        LaneMap::from_lanes(vec![lane(0.0, 3.5), lane(30.0, 3.5)], Vec::new()).unwrap(),
    ));
    assert_route_1_5m_left(&log, -1.5);
    assert_one_agent_10m_ahead(&log);
    // Without road edges: the lane surface (sampled, bisected to 1 mm).
    let mut centred = log_along(LogSource::ScenarioNet, |_| 0.0);
    centred.lanes = log.lanes.clone();
    assert_corridor_3_5m(&centred, 2e-3);
    // With road edges at ±1.75 m: exact.
    let edge = |y: f64| RoadLine {
        id: format!("edge-{y}"),
        kind: "ROAD_EDGE_BOUNDARY".into(),
        points: vec![[-100.0, y], [300.0, y]],
    };
    centred.lanes = Some(Arc::new(
        LaneMap::from_lanes(vec![lane(0.0, 3.5)], vec![edge(1.75), edge(-1.75)]).unwrap(),
    ));
    assert_corridor_3_5m(&centred, 1e-9);
}

#[test]
fn highway_env_groups_on_a_hand_made_scene() {
    // Two lanes at y = 0 and y = 4; the expert changes lane between 9 s and 11 s. At 8 s the
    // route is the lane it occupies 3 s later (y = 4): 1.5 m left of an ego at y = 2.5.
    let change = |t: f64| 4.0 * ((t - 9.0) / 2.0).clamp(0.0, 1.0);
    let mut log = log_along(LogSource::HighwayEnv, change);
    let centrelines = vec![
        vec![[-100.0, 0.0], [300.0, 0.0]],
        vec![[-100.0, 4.0], [300.0, 4.0]],
    ];
    log.lanes = Some(Arc::new(highway_lane_map(&centrelines, 3.5).unwrap()));
    assert_route_1_5m_left(&log, 2.5);
    // Earlier, 3 s ahead is still in the first lane.
    let obs = observe_at(&log, "route", 5_000_000, Pose2::new(25.0, -1.5, 0.0));
    assert!((obs.scene.route.unwrap()[0][1] - 1.5).abs() < 1e-9);
    // One lane 3.5 m wide: its borders are the road edges.
    let mut one = log_along(LogSource::HighwayEnv, |_| 0.0);
    one.lanes = Some(Arc::new(highway_lane_map(&centrelines[..1], 3.5).unwrap()));
    one.agents = vec![lead_vehicle(&one)];
    assert_one_agent_10m_ahead(&one);
    assert_corridor_3_5m(&one, 1e-9);
}

#[test]
fn a_source_without_the_group_is_a_clear_error() {
    let log = log_along(LogSource::Nuscenes, |_| 0.0);
    let scene = LogScene::new(&log);
    let e = scene
        .check(InputSet::parse("ego,drivable").unwrap(), T)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`drivable`") && e.contains("no drivable-area map"),
        "{e}"
    );
    assert!(
        scene
            .check(InputSet::parse("ego,route,agents").unwrap(), T)
            .is_ok()
    );
}

#[test]
fn mirrored_scene_groups_flip_their_lateral_axis() {
    let mut log = log_along(LogSource::Nuscenes, |_| 0.0);
    log.map = Some(Arc::new(corridor_polygon()));
    log.agents = vec![lead_vehicle(&log)];
    let obs = observe_at(&log, "all", T, Pose2::new(40.0, -1.0, 0.2));
    let m = obs.mirrored();
    let (r, rm) = (obs.scene.route.unwrap(), m.scene.route.unwrap());
    assert_eq!(rm[3], [r[3][0], -r[3][1]]);
    let (a, am) = (obs.scene.agents.unwrap(), m.scene.agents.unwrap());
    assert_eq!(
        (am[0][1], am[0][3], am[0][5]),
        (-a[0][1], -a[0][3], -a[0][5])
    );
    let (y, ym) = (obs.scene.rays.unwrap(), m.scene.rays.unwrap());
    assert_eq!((ym[0], ym[4], ym[12], ym[1]), (y[0], y[12], y[4], y[15]));
    assert_eq!(m.mirrored(), obs, "mirroring twice is the identity");
}

/// A standing ego's pose jitter must not bend its route: an ego that drives 10 m along x and
/// then stands for 15 s, its positions jittering by 3 cm (metres of arc length in all), sees
/// its route continue straight ahead along x; a log that never moves gets the straight line
/// along its heading.
#[test]
fn a_standing_egos_jitter_does_not_bend_its_log_path_route() {
    let mut samples: Vec<(i64, Pose2)> = (0..=20)
        .map(|k| (k * 100_000, Pose2::new(0.5 * k as f64, 0.0, 0.0)))
        .collect();
    for k in 21..=170 {
        let j = if k % 2 == 0 { 0.03 } else { -0.03 };
        let jy = if k % 3 == 0 { 0.03 } else { -0.03 };
        samples.push((k * 100_000, Pose2::new(10.0 + j, jy, 0.0)));
    }
    let ego = derive_ego_states(&samples);
    let standing = |ego| DrivingLog {
        name: "standing".into(),
        token: "t".into(),
        location: "test".into(),
        keyframes: (0..170).step_by(5).collect(),
        ego,
        agents: Vec::new(),
        map: None,
        lanes: None,
        source: LogSource::Nuscenes,
    };
    let log = standing(ego);
    let t = 12_000_000;
    let obs = observe_at(&log, "route", t, Pose2::new(10.0, 0.0, 0.0));
    let r = obs.scene.route.expect("route group");
    for (k, p) in r.iter().enumerate() {
        let want = ROUTE_SPACING_M * (k + 1) as f64;
        assert!(
            (p[0] - want).abs() < 0.1 && p[1].abs() < 0.1,
            "route point {k}: {p:?}, want ({want}, 0)"
        );
    }
    let never = standing(derive_ego_states(
        &(0..=60)
            .map(|k| {
                (
                    k * 100_000,
                    Pose2::new(3.0, 4.0, std::f64::consts::FRAC_PI_2),
                )
            })
            .collect::<Vec<_>>(),
    ));
    let obs = observe_at(
        &never,
        "route",
        3_000_000,
        Pose2::new(3.0, 4.0, std::f64::consts::FRAC_PI_2),
    );
    let r = obs.scene.route.expect("a route for a log that never moves");
    assert!(
        (r[0][0] - ROUTE_SPACING_M).abs() < 1e-9 && r[0][1].abs() < 1e-9,
        "{:?}",
        r[0]
    );
}
