//! Integration tests of the ScenarioNet loader (`sim_eval::data::scenarionet`) and of the
//! lane map it builds.
//!
//! Environment (the tests panic when it is missing; they never skip):
//! * `VIRTUAL_ENV`, else the repository's `.venv`: a venv with numpy (`python/requirements.txt`);
//!   its `bin/python` also writes the malformed pickles of the bad-input tests.
//! * `NUSCENES_DATAROOT`: the nuScenes tables (the folder that holds `v1.0-mini/`), the
//!   reference the ScenarioNet scenes are compared with.
//! * `SCENARIONET_PATH`: the folder of ScenarioNet scenario pickles of the same scenes;
//!   defaults to `$NUSCENES_DATAROOT/../scenarionet/nuscenes-mini`.

mod common;
use common::dataroot;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Instant;

use sim_eval::data::scenarionet::{
    SCENARIONET_ENV, ScenarioNetLog, load_scenarionet, load_scenarionet_detailed,
};
use sim_eval::data::types::{
    DrivingLog, EGO_LENGTH, EGO_WIDTH, NUSCENES_ATTRIBUTION, Pose2, wrap_angle,
};
use sim_eval::data::{LoadOptions, load_nuscenes};
use sim_eval::util::python::{PythonEnv, resolve_python_env};

const CHILD_ENV: &str = "SIM_EVAL_SCENARIONET_TEST_CHILD";

/// `$SCENARIONET_PATH`, else `$NUSCENES_DATAROOT/../scenarionet/nuscenes-mini`.
fn scenarionet_dir() -> PathBuf {
    match std::env::var_os(SCENARIONET_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => dataroot()
            .join("..")
            .join("scenarionet")
            .join("nuscenes-mini"),
    }
}

fn venv() -> PythonEnv {
    resolve_python_env(None).unwrap_or_else(|e| {
        panic!("the ScenarioNet tests need a venv with numpy (scripts/test makes .venv): {e:#}")
    })
}

fn venv_python() -> PathBuf {
    venv().venv.join("bin").join("python")
}

/// Run a Python snippet with the venv's interpreter; `argv[1..]` are `args`.
fn run_python(code: &str, args: &[&Path]) -> String {
    let out = Command::new(venv_python())
        .arg("-c")
        .arg(code)
        .args(args)
        .output()
        .expect("run the venv's python");
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn scenarionet_logs() -> &'static [ScenarioNetLog] {
    static LOGS: OnceLock<Vec<ScenarioNetLog>> = OnceLock::new();
    LOGS.get_or_init(|| {
        let t = Instant::now();
        let logs = load_scenarionet_detailed(&scenarionet_dir(), &venv())
            .expect("load the ScenarioNet scenes");
        println!(
            "loaded {} ScenarioNet scenarios in {:.2} s",
            logs.len(),
            t.elapsed().as_secs_f64()
        );
        logs
    })
}

fn nuscenes_logs() -> &'static [DrivingLog] {
    static LOGS: OnceLock<Vec<DrivingLog>> = OnceLock::new();
    LOGS.get_or_init(|| {
        load_nuscenes(&dataroot(), &LoadOptions::default()).expect("load the nuScenes tables")
    })
}

fn load_err(path: &Path) -> String {
    match load_scenarionet(path, &venv()) {
        Ok(logs) => panic!(
            "expected an error for {}, loaded {} logs",
            path.display(),
            logs.len()
        ),
        Err(e) => format!("{e:#}"),
    }
}

fn assert_contains(text: &str, parts: &[&str]) {
    for p in parts {
        assert!(text.contains(p), "error {text:?} does not contain {p:?}");
    }
}

fn pose_err(a: &Pose2, b: &Pose2) -> (f64, f64) {
    (
        (a.x - b.x).hypot(a.y - b.y),
        wrap_angle(a.yaw - b.yaw).abs(),
    )
}

// ---------------------------------------------------------------------------------------------
// Agreement with the official-table loader.

#[test]
fn ego_poses_agree_with_the_nuscenes_tables() {
    let sn = scenarionet_logs();
    let ns = nuscenes_logs();
    let sn_names: Vec<&str> = sn.iter().map(|s| s.log.name.as_str()).collect();
    let ns_names: Vec<&str> = ns.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(sn_names, ns_names, "same scenes, sorted by name");
    assert_eq!(sn.len(), 10);

    let (mut worst_kf, mut worst_all, mut worst_yaw, mut worst_dt) = (0.0f64, 0.0f64, 0.0f64, 0i64);
    let mut exact_time_scenes = 0;
    for (s, n) in sn.iter().zip(ns) {
        let l = &s.log;
        assert_eq!(l.token, n.token, "{}: scenario token = scene token", l.name);
        assert_eq!(l.location, n.location, "{}", l.name);
        assert_eq!(s.dataset, "nuscenes");
        assert_eq!(s.attribution, NUSCENES_ATTRIBUTION, "{}", l.name);
        assert!(
            (s.step_s - 0.1).abs() < 1e-9,
            "{}: step {}",
            l.name,
            s.step_s
        );
        assert_eq!(l.ego.len(), n.ego.len(), "{}: ego samples", l.name);
        assert_eq!(l.keyframes, n.keyframes, "{}: keyframe indices", l.name);
        assert_eq!(l.ego[0].t_us, 0);
        // Keyframes are at exact multiples of 0.5 s from the first ego sample.
        for (k, &i) in l.keyframes.iter().enumerate() {
            assert_eq!(
                l.ego[i].t_us,
                k as i64 * 500_000,
                "{}: keyframe {k}",
                l.name
            );
        }
        for &i in &l.keyframes {
            let (d, y) = pose_err(&l.ego[i].pose, &n.ego[i].pose);
            worst_kf = worst_kf.max(d);
            worst_yaw = worst_yaw.max(y);
            assert!(d <= 1e-6, "{}: keyframe pose {i} differs by {d} m", l.name);
            assert!(y <= 1e-9, "{}: keyframe yaw {i} differs by {y} rad", l.name);
            let dt = (l.ego[i].t_us - (n.ego[i].t_us - n.ego[0].t_us)).abs();
            worst_dt = worst_dt.max(dt);
        }
        for (a, b) in l.ego.iter().zip(&n.ego) {
            worst_all = worst_all.max(pose_err(&a.pose, &b.pose).0);
        }
        // Same derived motion where the tables have exact 0.1 s steps; elsewhere (the real,
        // irregular keyframe times of scenes 0103 and 0916) ScenarioNet's uniform 0.1 s steps
        // shift the times and so the finite-difference speeds.
        if n.ego.windows(2).all(|w| w[1].t_us - w[0].t_us == 100_000) {
            exact_time_scenes += 1;
            for (a, b) in l.ego.iter().zip(&n.ego) {
                assert_eq!(a.t_us, b.t_us - n.ego[0].t_us, "{}", l.name);
                assert!(
                    (a.speed - b.speed).abs() < 1e-6,
                    "{}: speed {} vs {}",
                    l.name,
                    a.speed,
                    b.speed
                );
            }
        } else {
            let dt = l
                .ego
                .iter()
                .zip(&n.ego)
                .map(|(a, b)| (a.t_us - (b.t_us - n.ego[0].t_us)).abs())
                .max()
                .unwrap();
            let dv = l
                .ego
                .iter()
                .zip(&n.ego)
                .map(|(a, b)| (a.speed - b.speed).abs())
                .fold(0.0, f64::max);
            println!(
                "{}: real table times; ScenarioNet's times differ by up to {:.1} ms, speeds by up to {dv:.2} m/s",
                l.name,
                dt as f64 / 1e3
            );
        }
        assert!(
            s.ego_size_swapped,
            "{}: the nuScenes conversion swaps the ego's length and width",
            l.name
        );
        assert!(
            (s.ego_size[1] - EGO_LENGTH).abs() < 0.01 && (s.ego_size[0] - EGO_WIDTH).abs() < 0.01,
            "{:?}",
            s.ego_size
        );
    }
    println!(
        "ego agreement over 10 scenes: keyframe position ≤ {worst_kf:.3e} m, all 10 Hz samples ≤ {worst_all:.3e} m, \
         keyframe yaw ≤ {worst_yaw:.3e} rad; keyframe times (relative to the first sample) differ by ≤ {:.1} ms \
         (the tables' real keyframe times in scenes 0103/0916)",
        worst_dt as f64 / 1e3
    );
    assert_eq!(
        exact_time_scenes, 8,
        "scenes whose tables have exact 0.1 s steps"
    );
    assert!(worst_dt < 200_000, "keyframe times differ by {worst_dt} µs");
}

#[test]
fn agents_agree_with_the_nuscenes_annotations() {
    let sn = scenarionet_logs();
    let ns = nuscenes_logs();
    let (mut ann_ns, mut ann_sn_kf, mut poses_sn) = (0usize, 0usize, 0usize);
    let mut worst = 0.0f64;
    for (s, n) in sn.iter().zip(ns) {
        let l = &s.log;
        let kf_t: Vec<i64> = l.keyframes.iter().map(|&i| l.ego[i].t_us).collect();
        let kf_ns: HashMap<i64, usize> = n
            .keyframes
            .iter()
            .enumerate()
            .map(|(k, &i)| (n.ego[i].t_us, k))
            .collect();
        let ids_sn: HashSet<&str> = l.agents.iter().map(|a| a.id.as_str()).collect();
        let ids_ns: HashSet<&str> = n.agents.iter().map(|a| a.id.as_str()).collect();
        assert_eq!(ids_sn, ids_ns, "{}: agent ids = instance tokens", l.name);
        let by_id: HashMap<&str, _> = l.agents.iter().map(|a| (a.id.as_str(), a)).collect();
        for a in &n.agents {
            let b = by_id[a.id.as_str()];
            assert_eq!(a.category, b.category, "{}: {}", l.name, a.id);
            assert_eq!(a.class, b.class, "{}: {}", l.name, a.id);
            assert_eq!(a.size, b.size, "{}: {}", l.name, a.id);
            // Every annotation is a valid ScenarioNet step at the same keyframe.
            for p in &a.poses {
                let k = kf_ns[&p.t_us];
                let t = kf_t[k];
                let q =
                    b.poses.iter().find(|q| q.t_us == t).unwrap_or_else(|| {
                        panic!("{}: {} has no pose at keyframe {k}", l.name, a.id)
                    });
                let (d, y) = pose_err(&p.pose, &q.pose);
                worst = worst.max(d);
                assert!(
                    d <= 1e-6 && y <= 1e-9,
                    "{}: {} at keyframe {k}: {d} m, {y} rad",
                    l.name,
                    a.id
                );
            }
            let at_kf = b
                .poses
                .iter()
                .filter(|q| kf_t.binary_search(&q.t_us).is_ok())
                .count();
            assert_eq!(
                at_kf,
                a.poses.len(),
                "{}: {} annotations vs valid keyframe steps",
                l.name,
                a.id
            );
            ann_ns += a.poses.len();
            ann_sn_kf += at_kf;
            poses_sn += b.poses.len();
        }
    }
    println!(
        "agents: {ann_ns} table annotations, {ann_sn_kf} valid ScenarioNet keyframe steps, {poses_sn} valid 10 Hz steps \
         ({:.2}× the annotations; ScenarioNet interpolates between keyframes); keyframe poses agree within {worst:.1e} m",
        poses_sn as f64 / ann_ns as f64
    );
    assert_eq!(ann_ns, 18389);
    assert_eq!(ann_sn_kf, ann_ns);
    // Interpolated at 10 Hz between keyframes: about 5× (less the tail after each last keyframe).
    assert!(
        poses_sn > 4 * ann_ns && poses_sn < 5 * ann_ns,
        "{poses_sn} vs {ann_ns}"
    );
}

/// The loader keeps exactly the valid steps of each track: counted independently by numpy.
#[test]
fn validity_is_respected() {
    let dir = scenarionet_dir();
    let file = dir.join("scene-0061.pkl");
    let code = r#"
import pickle, sys, json
d = pickle.load(open(sys.argv[1], 'rb'))
out = {}
for k, t in d['tracks'].items():
    v = t['state']['valid'] > 0.5
    out[k] = [int(i) for i in v.nonzero()[0]]
print(json.dumps(out))
"#;
    let valid: BTreeMap<String, Vec<i64>> =
        serde_json::from_str(&run_python(code, &[&file])).unwrap();
    let logs = load_scenarionet(&file, &venv()).unwrap();
    assert_eq!(logs.len(), 1);
    let l = &logs[0];
    assert_eq!(l.name, "scene-0061");
    assert_eq!(valid["ego"].len(), l.ego.len());
    let mut gaps = 0;
    for a in &l.agents {
        let steps: Vec<i64> = a.poses.iter().map(|p| p.t_us / 100_000).collect();
        assert!(a.poses.iter().all(|p| p.t_us % 100_000 == 0));
        assert_eq!(steps, valid[&a.id], "{}", a.id);
        // Absent outside its valid steps.
        let (first, last) = (a.poses[0].t_us, a.poses.last().unwrap().t_us);
        assert!(a.pose_at(first - 100_000).is_none() && a.pose_at(last + 100_000).is_none());
        gaps += steps.windows(2).filter(|w| w[1] - w[0] > 1).count();
    }
    let with_valid = valid
        .iter()
        .filter(|(k, v)| k.as_str() != "ego" && !v.is_empty())
        .count();
    assert_eq!(l.agents.len(), with_valid);
    println!(
        "scene-0061: {} agents, {gaps} gaps in validity",
        l.agents.len()
    );
}

// ---------------------------------------------------------------------------------------------
// Lanes.

#[test]
fn lane_maps_of_the_real_scenes() {
    let sn = scenarionet_logs();
    let ns = nuscenes_logs();
    let (mut centre_off, mut corner_off, mut samples) = (0usize, 0usize, 0usize);
    let (mut lane_on_area_off, mut area_on_lane_off, mut grid_pts) = (0usize, 0usize, 0usize);
    let mut queries = 0usize;
    let mut elapsed = 0.0;
    for (s, n) in sn.iter().zip(ns) {
        let l = &s.log;
        let lanes = l
            .lanes
            .as_ref()
            .unwrap_or_else(|| panic!("{}: no lane map", l.name));
        assert!(
            lanes.lanes().len() > 50 && !lanes.road_lines().is_empty(),
            "{}",
            l.name
        );
        assert!(
            lanes
                .lanes()
                .iter()
                .all(|x| x.kind.starts_with("LANE_") && x.width.is_none())
        );
        let mut corners = Vec::new();
        for e in &l.ego {
            let (c, sn_) = (e.pose.yaw.cos(), e.pose.yaw.sin());
            samples += 1;
            centre_off += lanes.offroad(e.pose.xy()) as usize;
            let mut any = false;
            for (dl, dw) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                let (a, b) = (dl * EGO_LENGTH / 2.0, dw * EGO_WIDTH / 2.0);
                let p = [e.pose.x + a * c - b * sn_, e.pose.y + a * sn_ + b * c];
                corners.push(p);
                any |= lanes.offroad(p);
            }
            corner_off += any as usize;
        }
        let t = Instant::now();
        for _ in 0..50 {
            for &p in &corners {
                std::hint::black_box(lanes.offroad(std::hint::black_box(p)));
            }
        }
        elapsed += t.elapsed().as_secs_f64();
        queries += 50 * corners.len();
        // Lane rule vs the drivable area, on a 2 m grid around the ego path.
        if let Some(area) = &n.map {
            let (x0, x1) = l
                .ego
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |a, e| {
                    (a.0.min(e.pose.x), a.1.max(e.pose.x))
                });
            let (y0, y1) = l
                .ego
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |a, e| {
                    (a.0.min(e.pose.y), a.1.max(e.pose.y))
                });
            let mut x = x0 - 30.0;
            while x <= x1 + 30.0 {
                let mut y = y0 - 30.0;
                while y <= y1 + 30.0 {
                    let (on_lane, on_area) = (!lanes.offroad([x, y]), area.contains([x, y]));
                    grid_pts += 1;
                    lane_on_area_off += (on_lane && !on_area) as usize;
                    area_on_lane_off += (on_area && !on_lane) as usize;
                    y += 2.0;
                }
                x += 2.0;
            }
        }
        // Drawing: lines near the ego's start.
        let p = l.ego[0].pose.xy();
        assert!(
            !lanes
                .lines_near([p[0] - 30.0, p[1] - 30.0], [p[0] + 30.0, p[1] + 30.0])
                .is_empty()
        );
    }
    let per = elapsed / queries as f64;
    println!(
        "lane rule on the expert ego: centre off-road at {centre_off} of {samples} samples, some corner off-road at \
         {corner_off} ({:.2} %); offroad() {:.3} µs/query on the real lane maps",
        100.0 * corner_off as f64 / samples as f64,
        per * 1e6
    );
    if grid_pts > 0 {
        println!(
            "lane rule vs drivable area on {grid_pts} grid points near the ego paths: on a lane but outside the area \
             {:.1} %, inside the area but off every lane {:.1} %",
            100.0 * lane_on_area_off as f64 / grid_pts as f64,
            100.0 * area_on_lane_off as f64 / grid_pts as f64
        );
    }
    assert!(
        centre_off * 100 <= samples,
        "the expert's centre is off-road at {centre_off} of {samples} samples"
    );
    assert!(per < 20e-6, "offroad() takes {per} s");
}

// ---------------------------------------------------------------------------------------------
// Synthetic scenarios: every lane-width layout, and the dataset named in the metadata.

/// Write a small ScenarioNet scenario (one ego track, one lane per width layout) to `argv[1]`:
/// `argv[2]` is `metadata.dataset` (`-` leaves it out), `argv[3]` a lane-width case.
const WRITE_SYNTHETIC: &str = r#"
import pickle, sys
import numpy as np
out, dataset, case = sys.argv[1], sys.argv[2], sys.argv[3]
T, N = 11, 30
state = {
    "position": np.stack([np.arange(T) * 1.0, np.zeros(T), np.zeros(T)], 1),
    "heading": np.zeros(T), "velocity": np.zeros((T, 2)), "valid": np.ones(T, dtype=bool),
    "length": np.full((T, 1), 4.5), "width": np.full((T, 1), 1.9), "height": np.full((T, 1), 1.6),
}
pl = np.stack([np.arange(N) * 1.0, np.zeros(N), np.zeros(N)], 1).astype(np.float32)
def lane(**kw):
    return dict(type="LANE_SURFACE_STREET", polyline=pl, **kw)
feats = {
    "pairs": lane(width=np.tile([[1.5, 1.75]], (N, 1)).astype(np.float32)),  # Waymo: 3.25
    "one_side": lane(width=np.tile([[0.0, 1.875]], (N, 1)).astype(np.float32)),  # mirrored: 3.75
    "per_point": lane(width=np.array([2.0] * 10 + [3.0] * 11 + [4.0] * 9)),  # median 3.0
    "per_point_col": lane(width=np.full((N, 1), 2.5)),
    "scalar": lane(width=np.float64(4.0)),
    "zeros": lane(width=np.zeros((N, 2), dtype=np.float32)),  # Argoverse 2: none known
    "none": lane(),
}
if case == "bad_shape":
    feats["bad"] = lane(width=np.ones((N, 3)))
elif case == "negative":
    w = np.ones((N, 2)); w[4, 1] = -0.5
    feats["neg"] = lane(width=w)
meta = {"sdc_id": "ego", "ts": np.arange(T) * 0.1, "map": "synthetic", "scenario_token": "syn"}
if dataset != "-":
    meta["dataset"] = dataset
d = {"id": "syn-" + dataset, "length": T, "metadata": meta,
     "tracks": {"ego": {"type": "VEHICLE", "state": state, "metadata": {"type": "VEHICLE"}}},
     "map_features": feats}
pickle.dump(d, open(out, "wb"))
"#;

fn write_synthetic(dir: &Path, dataset: &str, case: &str) -> PathBuf {
    let out = dir.join(format!("syn-{dataset}-{case}.pkl"));
    run_python(
        WRITE_SYNTHETIC,
        &[&out, Path::new(dataset), Path::new(case)],
    );
    out
}

#[test]
fn lane_widths_of_every_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let f = write_synthetic(tmp.path(), "waymo", "ok");
    let logs = load_scenarionet_detailed(&f, &venv()).unwrap();
    let lanes = logs[0].log.lanes.as_ref().expect("a lane map");
    let widths: BTreeMap<&str, Option<f64>> = lanes
        .lanes()
        .iter()
        .map(|l| (l.id.as_str(), l.width))
        .collect();
    let expected: BTreeMap<&str, Option<f64>> = [
        ("pairs", Some(3.25)),
        ("one_side", Some(3.75)),
        ("per_point", Some(3.0)),
        ("per_point_col", Some(2.5)),
        ("scalar", Some(4.0)),
        ("zeros", None),
        ("none", None),
    ]
    .into_iter()
    .collect();
    assert_eq!(widths, expected);

    let f = write_synthetic(tmp.path(), "waymo", "bad_shape");
    assert_contains(
        &load_err(&f),
        &[
            &f.display().to_string(),
            "map feature 'bad'",
            "width has shape (30, 3)",
            "(N, 2)",
        ],
    );
    let f = write_synthetic(tmp.path(), "waymo", "negative");
    assert_contains(
        &load_err(&f),
        &[
            &f.display().to_string(),
            "map feature \"neg\"",
            "width[4, 1 (right)] = -0.5",
        ],
    );
}

#[test]
fn attribution_comes_from_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            "waymo",
            "Waymo Open Dataset, Waymo LLC, Waymo Dataset License Agreement for Non-Commercial Use"
                .to_owned(),
        ),
        ("nuscenes", NUSCENES_ATTRIBUTION.to_owned()),
        ("nuplan", "nuPlan, Motional, CC BY-NC-SA 4.0".to_owned()),
        ("av2", "Argoverse 2, Argo AI, CC BY-NC-SA 4.0".to_owned()),
        (
            "kitti",
            "unknown dataset \"kitti\" (licence unknown: check it before sharing outputs)"
                .to_owned(),
        ),
        (
            "-",
            "unknown dataset \"\" (licence unknown: check it before sharing outputs)".to_owned(),
        ),
    ];
    for (dataset, line) in cases {
        let f = write_synthetic(tmp.path(), dataset, "ok");
        let logs = load_scenarionet_detailed(&f, &venv()).unwrap();
        let expected_name = if dataset == "-" { "" } else { dataset };
        assert_eq!(logs[0].dataset, expected_name);
        assert_eq!(logs[0].attribution, line, "{dataset}");
    }
}

// ---------------------------------------------------------------------------------------------
// Folders and bad input.

const WRITE_PICKLE: &str = r#"
import pickle, sys, collections
import numpy as np
src, out, case = sys.argv[1], sys.argv[2], sys.argv[3]
d = pickle.load(open(src, 'rb'))
if case == 'list':
    obj = [1, 2, 3]
elif case == 'dict':
    obj = {'metadata': {'sdc_id': 'ego'}, 'foo': 1}
elif case == 'no_sdc':
    del d['metadata']['sdc_id']; obj = d
elif case == 'mismatch':
    k = sorted(t for t in d['tracks'] if t != 'ego')[0]
    d['tracks'][k]['state']['heading'] = d['tracks'][k]['state']['heading'][:-3]
    obj = d
elif case == 'counter':
    obj = collections.Counter('abc')
elif case == 'renamed':
    d['id'] = d['id'] + '-copy'; obj = d
if case == 'text':
    open(out, 'w').write('hello, not a pickle\n')
else:
    pickle.dump(obj, open(out, 'wb'))
"#;

/// Write `case` (derived from `scene-0061.pkl`) to `dir/name`.
fn write_case(dir: &Path, name: &str, case: &str) -> PathBuf {
    let src = scenarionet_dir().join("scene-0061.pkl");
    let out = dir.join(name);
    run_python(WRITE_PICKLE, &[&src, &out, Path::new(case)]);
    out
}

#[test]
fn bad_input_gives_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();

    let f = write_case(d, "list.pkl", "list");
    let e = load_err(&f);
    assert_contains(
        &e,
        &[
            &f.display().to_string(),
            "not a ScenarioNet scenario",
            "holds a list",
            "'metadata' and 'tracks'",
        ],
    );

    let f = write_case(d, "dict.pkl", "dict");
    let e = load_err(&f);
    assert_contains(
        &e,
        &[
            &f.display().to_string(),
            "not a ScenarioNet scenario",
            "no 'tracks'",
            "'foo'",
        ],
    );

    let f = write_case(d, "no_sdc.pkl", "no_sdc");
    let e = load_err(&f);
    assert_contains(&e, &[&f.display().to_string(), "no 'sdc_id'"]);

    let f = write_case(d, "mismatch.pkl", "mismatch");
    let e = load_err(&f);
    assert_contains(
        &e,
        &[
            &f.display().to_string(),
            "state arrays have mismatched lengths",
            "heading 188",
            "position 191",
        ],
    );

    let f = write_case(d, "text.pkl", "text");
    let e = load_err(&f);
    assert_contains(&e, &[&f.display().to_string(), "UnpicklingError"]);

    // Pickles run code when loaded: anything but numpy arrays and plain containers is refused.
    let f = write_case(d, "counter.pkl", "counter");
    let e = load_err(&f);
    assert_contains(
        &e,
        &[
            &f.display().to_string(),
            "collections.Counter",
            "does not run arbitrary pickle code",
        ],
    );

    let missing = d.join("nope");
    let e = load_err(&missing);
    assert_contains(&e, &[&missing.display().to_string(), "does not exist"]);

    let empty = d.join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = load_err(&empty);
    assert_contains(
        &e,
        &[
            &empty.display().to_string(),
            "no ScenarioNet scenario files",
        ],
    );

    // A folder with one bad file fails, naming that file.
    let mixed = d.join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    std::fs::copy(
        scenarionet_dir().join("scene-0103.pkl"),
        mixed.join("scene-0103.pkl"),
    )
    .unwrap();
    let bad = write_case(&mixed, "zz.pkl", "list");
    let e = load_err(&mixed);
    assert_contains(
        &e,
        &[&bad.display().to_string(), "not a ScenarioNet scenario"],
    );

    // Two scenarios with the same id.
    let dup = d.join("dup");
    std::fs::create_dir(&dup).unwrap();
    std::fs::copy(scenarionet_dir().join("scene-0061.pkl"), dup.join("a.pkl")).unwrap();
    std::fs::copy(scenarionet_dir().join("scene-0061.pkl"), dup.join("b.pkl")).unwrap();
    let e = load_err(&dup);
    assert_contains(
        &e,
        &[
            "two ScenarioNet scenarios are named \"scene-0061\"",
            "a.pkl",
            "b.pkl",
        ],
    );
}

/// A dataset folder as ScenarioNet's converters write it: `dataset_summary.pkl` naming the
/// files and `dataset_mapping.pkl` their sub-folders.
#[test]
fn dataset_folder_with_summary_and_mapping() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let sub = root.join("part_0");
    std::fs::create_dir(&sub).unwrap();
    for s in ["scene-0916", "scene-0553"] {
        std::fs::copy(
            scenarionet_dir().join(format!("{s}.pkl")),
            sub.join(format!("sd_nuscenes_v1.0-mini_{s}.pkl")),
        )
        .unwrap();
    }
    // A stray pickle at the top level that the summary does not list is ignored.
    write_case(root, "stray.pkl", "list");
    let code = r#"
import pickle, sys
root = sys.argv[1]
names = ['sd_nuscenes_v1.0-mini_scene-0916.pkl', 'sd_nuscenes_v1.0-mini_scene-0553.pkl']
pickle.dump({n: {'id': n} for n in names}, open(root + '/dataset_summary.pkl', 'wb'))
pickle.dump({n: 'part_0' for n in names}, open(root + '/dataset_mapping.pkl', 'wb'))
"#;
    run_python(code, &[root]);
    let logs = load_scenarionet_detailed(root, &venv()).unwrap();
    let names: Vec<&str> = logs.iter().map(|s| s.log.name.as_str()).collect();
    assert_eq!(names, ["scene-0553", "scene-0916"]);
    assert!(
        logs[1]
            .file
            .ends_with("part_0/sd_nuscenes_v1.0-mini_scene-0916.pkl")
    );

    // A listed file that is missing is an error naming it.
    std::fs::remove_file(sub.join("sd_nuscenes_v1.0-mini_scene-0553.pkl")).unwrap();
    let e = load_err(root);
    assert_contains(
        &e,
        &[
            "dataset_summary.pkl",
            "sd_nuscenes_v1.0-mini_scene-0553.pkl",
            "does not exist",
        ],
    );
}

// ---------------------------------------------------------------------------------------------
// Checks that need a fresh process: a venv without numpy (an interpreter that imported numpy
// once keeps it), and the one-warning-per-file rule (stderr).

fn child(mode: &str) {
    match mode {
        "no_numpy" => {
            let fake = std::env::var_os("FAKE_VENV").unwrap();
            let env = resolve_python_env(Some(Path::new(&fake))).unwrap();
            match load_scenarionet(&scenarionet_dir().join("scene-0061.pkl"), &env) {
                Ok(_) => println!("CHILD-RESULT: loaded"),
                Err(e) => println!("CHILD-RESULT: {e:#}"),
            }
        }
        "warnings" => {
            let tmp = tempfile::tempdir().unwrap();
            for s in ["scene-0061", "scene-0103"] {
                std::fs::copy(
                    scenarionet_dir().join(format!("{s}.pkl")),
                    tmp.path().join(format!("{s}.pkl")),
                )
                .unwrap();
            }
            let logs = load_scenarionet(tmp.path(), &venv()).unwrap();
            println!("CHILD-RESULT: {} logs", logs.len());
        }
        m => panic!("unknown child mode {m}"),
    }
}

fn run_child(mode: &str, extra_env: &[(&str, &Path)]) -> (String, String) {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "--exact",
        "fresh_process_checks",
        "--nocapture",
        "--test-threads=1",
    ])
    .env(CHILD_ENV, mode);
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    if mode == "no_numpy" {
        // The child resolves FAKE_VENV only; nothing else must lead it to a numpy.
        cmd.env_remove("VIRTUAL_ENV");
    }
    let out = cmd.output().expect("re-run the test binary");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(
        out.status.success(),
        "child {mode} failed:\n{stdout}\n{stderr}"
    );
    let result = stdout
        .lines()
        .find_map(|l| l.split_once("CHILD-RESULT: ").map(|(_, r)| r))
        .unwrap_or_else(|| panic!("child {mode} printed no result:\n{stdout}\n{stderr}"))
        .to_owned();
    (result, stderr)
}

#[test]
fn fresh_process_checks() {
    if let Ok(mode) = std::env::var(CHILD_ENV) {
        return child(&mode);
    }
    let _ = venv(); // the clear message when there is no venv

    // A venv without numpy: the install command is named.
    let fake = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(fake.path().join("lib/python3.11/site-packages")).unwrap();
    let (result, _) = run_child("no_numpy", &[("FAKE_VENV", fake.path())]);
    assert_contains(
        &result,
        &[
            "sim_eval_scenarionet",
            "numpy",
            "pip install -r python/requirements.txt",
            &fake.path().display().to_string(),
        ],
    );

    // The ego length/width swap: one warning per file.
    let (result, stderr) = run_child("warnings", &[]);
    assert_eq!(result, "2 logs");
    let warnings: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("length") && l.contains("swapped"))
        .collect();
    assert_eq!(warnings.len(), 2, "{stderr}");
    assert!(
        warnings[0].contains("scene-0061.pkl") && warnings[1].contains("scene-0103.pkl"),
        "{warnings:?}"
    );
}
