//! Integration tests of the nuScenes loader.
//!
//! The tests on real data read the nuScenes mini tables from the folder named by
//! `NUSCENES_DATAROOT` (the folder that holds `v1.0-mini/` and `maps/`); they panic when the
//! variable is not set. The synthetic tests build small tables of their own in a tempdir.

mod common;
use common::dataroot;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde_json::{Value, json};
use sim_eval::data::types::{AgentClass, DrivingLog};
use sim_eval::data::{LoadOptions, load_nuscenes, resolve_dataroot, split_scenes};

const MINI: &str = "v1.0-mini";
const CITIES: [&str; 4] = [
    "boston-seaport",
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
];
const TABLES: [&str; 10] = [
    "scene.json",
    "sample.json",
    "sample_data.json",
    "ego_pose.json",
    "sample_annotation.json",
    "instance.json",
    "category.json",
    "log.json",
    "calibrated_sensor.json",
    "sensor.json",
];

fn no_maps() -> LoadOptions {
    LoadOptions {
        version: MINI.to_owned(),
        scenes: None,
        load_maps: false,
    }
}

fn load_mini() -> Vec<DrivingLog> {
    load_nuscenes(&dataroot(), &no_maps()).expect("load the mini tables")
}

fn err_text(root: &Path, opts: &LoadOptions) -> String {
    match load_nuscenes(root, opts) {
        Ok(logs) => panic!("expected an error, loaded {} logs", logs.len()),
        Err(e) => format!("{e:#}"),
    }
}

fn assert_contains(text: &str, parts: &[&str]) {
    for p in parts {
        assert!(text.contains(p), "error {text:?} does not contain {p:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Real mini data.

#[test]
fn mini_counts_match_the_release() {
    let logs = load_mini();
    assert_eq!(logs.len(), 10);
    let names: Vec<&str> = logs.iter().map(|l| l.name.as_str()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted, "logs are sorted by scene name");

    let keyframes: usize = logs.iter().map(|l| l.keyframes.len()).sum();
    assert_eq!(keyframes, 404, "samples (keyframes)");
    let poses: usize = logs.iter().map(|l| l.ego.len()).sum();
    assert_eq!(poses, 1980, "ego poses");
    for l in &logs {
        assert!(
            (191..=201).contains(&l.ego.len()),
            "{}: {} ego poses",
            l.name,
            l.ego.len()
        );
    }

    let ids: HashSet<&str> = logs
        .iter()
        .flat_map(|l| l.agents.iter().map(|a| a.id.as_str()))
        .collect();
    assert_eq!(ids.len(), 905, "distinct instances");
    let annotations: usize = logs
        .iter()
        .flat_map(|l| &l.agents)
        .map(|a| a.poses.len())
        .sum();
    assert_eq!(annotations, 18389, "annotations");
    let categories: HashSet<&str> = logs
        .iter()
        .flat_map(|l| l.agents.iter().map(|a| a.category.as_str()))
        .collect();
    assert_eq!(categories.len(), 15, "categories");

    for l in &logs {
        assert!(
            CITIES.contains(&l.location.as_str()),
            "{}: location {}",
            l.name,
            l.location
        );
        assert_eq!(l.token.len(), 32, "{}: scene token {}", l.name, l.token);
        assert!(l.map.is_none());
    }
}

#[test]
fn mini_scenes_are_the_official_splits() {
    let logs = load_mini();
    let mut expected = split_scenes(MINI, "mini_train").unwrap();
    expected.extend(split_scenes(MINI, "mini_val").unwrap());
    expected.sort();
    let names: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    assert_eq!(names, expected);
    assert_eq!(
        split_scenes(MINI, "mini_val").unwrap(),
        ["scene-0103", "scene-0916"]
    );
}

#[test]
fn mini_time_structure() {
    for l in load_mini() {
        assert!(
            l.ego.windows(2).all(|w| w[0].t_us < w[1].t_us),
            "{}: ego time order",
            l.name
        );
        assert!(
            l.keyframes.windows(2).all(|w| w[0] < w[1]),
            "{}: keyframe order",
            l.name
        );
        assert!(l.keyframes.iter().all(|&k| k < l.ego.len()));
        // 2 Hz keyframes. The real keyframe times (scene-0103, scene-0916) are sometimes one
        // lidar sweep early or late, so single gaps range 0.40-0.60 s; the median is 0.5 s.
        let mut gaps: Vec<f64> = l
            .keyframes
            .windows(2)
            .map(|w| (l.ego[w[1]].t_us - l.ego[w[0]].t_us) as f64 * 1e-6)
            .collect();
        assert!(
            gaps.iter().all(|&dt| (0.35..=0.65).contains(&dt)),
            "{}: keyframe gaps {gaps:?}",
            l.name
        );
        gaps.sort_by(f64::total_cmp);
        let median = gaps[gaps.len() / 2];
        assert!(
            (0.45..=0.55).contains(&median),
            "{}: median keyframe gap {median} s",
            l.name
        );
        // The 10 Hz ego track between keyframes.
        for w in l.ego.windows(2) {
            let dt = (w[1].t_us - w[0].t_us) as f64 * 1e-6;
            assert!(dt > 0.0 && dt < 0.2, "{}: ego poses {dt} s apart", l.name);
        }
        // Agents are annotated at keyframes: their times are keyframe times.
        let kf_times: HashSet<i64> = l.keyframes.iter().map(|&k| l.ego[k].t_us).collect();
        for a in &l.agents {
            assert!(!a.poses.is_empty());
            assert!(
                a.poses.windows(2).all(|w| w[0].t_us < w[1].t_us),
                "{}: {} order",
                l.name,
                a.id
            );
            assert!(
                a.poses.iter().all(|p| kf_times.contains(&p.t_us)),
                "{}: {} off keyframes",
                l.name,
                a.id
            );
            assert!(
                a.size.iter().all(|&s| s > 0.0 && s < 30.0),
                "{}: {} size {:?}",
                l.name,
                a.id,
                a.size
            );
            assert_eq!(a.class, AgentClass::from_nuscenes_category(&a.category));
        }
    }
}

#[test]
fn mini_scene_0103_is_plausible() {
    let logs = load_mini();
    let l = logs.iter().find(|l| l.name == "scene-0103").unwrap();
    assert_eq!(l.location, "boston-seaport");
    let max = l.ego.iter().map(|e| e.speed).fold(f64::MIN, f64::max);
    let min = l.ego.iter().map(|e| e.speed).fold(f64::MAX, f64::min);
    assert!(min >= -0.5 && max <= 20.0, "speed range {min}..{max} m/s");
    let mean = l.ego.iter().map(|e| e.speed).sum::<f64>() / l.ego.len() as f64;
    assert!(mean > 1.0, "mean speed {mean} m/s");
    // Path length from poses matches the integral of speed over time.
    let path: f64 = l
        .ego
        .windows(2)
        .map(|w| (w[1].pose.x - w[0].pose.x).hypot(w[1].pose.y - w[0].pose.y))
        .sum();
    let integral: f64 = l
        .ego
        .windows(2)
        .map(|w| 0.5 * (w[0].speed + w[1].speed) * (w[1].t_us - w[0].t_us) as f64 * 1e-6)
        .sum();
    assert!(
        (path - integral).abs() < 0.05 * path,
        "path {path} m vs speed integral {integral} m"
    );
    // The tables' ego track has a few pose glitches (e.g. a 0.3 m step back near the end of
    // this scene), so bound typical values, not extremes.
    let mut acc: Vec<f64> = l.ego.iter().map(|e| e.accel.abs()).collect();
    acc.sort_by(f64::total_cmp);
    assert!(
        acc[acc.len() / 2] < 3.0,
        "median |accel| {} m/s2",
        acc[acc.len() / 2]
    );
    assert!(l.ego.iter().all(|e| e.yaw_rate.abs() < 1.0));
    assert!(l.agents.iter().any(|a| a.class == AgentClass::Vehicle));
    assert!(l.agents.iter().any(|a| a.class == AgentClass::Pedestrian));
}

#[test]
fn mini_scene_selection() {
    let all = load_mini();
    let opts = LoadOptions {
        scenes: Some(vec![
            "scene-0916".into(),
            "scene-0103".into(),
            "scene-0916".into(),
        ]),
        ..no_maps()
    };
    let some = load_nuscenes(&dataroot(), &opts).unwrap();
    let names: Vec<&str> = some.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(names, ["scene-0103", "scene-0916"]);
    for l in &some {
        let full = all.iter().find(|f| f.name == l.name).unwrap();
        assert_eq!(l.ego, full.ego);
        assert_eq!(l.keyframes, full.keyframes);
        assert_eq!(l.agents, full.agents);
    }
}

/// Prints the load time (no wall-clock assertion: the figure depends on the machine).
#[test]
fn mini_load_time() {
    let root = dataroot();
    let t = Instant::now();
    let logs = load_nuscenes(&root, &no_maps()).unwrap();
    let s = t.elapsed().as_secs_f64();
    eprintln!("loaded {} mini scenes in {:.3} s", logs.len(), s);
    assert_eq!(logs.len(), 10);
}

#[test]
fn mini_maps_are_loaded_once_per_location() {
    let opts = LoadOptions {
        load_maps: true,
        ..no_maps()
    };
    let logs = load_nuscenes(&dataroot(), &opts).expect("load with maps");
    for l in &logs {
        assert!(l.map.is_some(), "{}: no map for {}", l.name, l.location);
    }
    for a in &logs {
        for b in &logs {
            if a.location == b.location {
                assert!(Arc::ptr_eq(
                    a.map.as_ref().unwrap(),
                    b.map.as_ref().unwrap()
                ));
            }
        }
    }
}

#[test]
fn resolve_dataroot_prefers_the_flag() {
    let p = resolve_dataroot(Some(Path::new("/some/where"))).unwrap();
    assert_eq!(p, PathBuf::from("/some/where"));
}

// ---------------------------------------------------------------------------------------------
// Bad input, on a copy of the mini tables.

/// A temporary data root with a copy of the mini tables (no maps).
fn mini_copy() -> tempfile::TempDir {
    let src = dataroot().join(MINI);
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join(MINI);
    std::fs::create_dir(&dst).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name();
        if name.to_string_lossy().ends_with(".json") {
            // read + write, so the copy is writable even when the source is read-only
            std::fs::write(dst.join(&name), std::fs::read(entry.path()).unwrap()).unwrap();
        }
    }
    tmp
}

fn table(root: &Path, name: &str) -> PathBuf {
    root.join(MINI).join(name)
}

fn read_text(root: &Path, name: &str) -> String {
    std::fs::read_to_string(table(root, name)).unwrap()
}

/// 1-based line of byte `offset`.
fn line_of(text: &str, offset: usize) -> usize {
    text[..offset].matches('\n').count() + 1
}

/// The `"token"` value of the last row that starts before `offset`.
fn token_before(text: &str, offset: usize) -> String {
    let at = text[..offset].rfind("\"token\": \"").unwrap() + "\"token\": \"".len();
    text[at..at + text[at..].find('"').unwrap()].to_owned()
}

/// Replace the first number after the `nth` occurrence of `"<field>": [` with `lit`; returns
/// (line, row token) of the replacement.
fn replace_number(root: &Path, name: &str, field: &str, nth: usize, lit: &str) -> (usize, String) {
    let text = read_text(root, name);
    let key = format!("\"{field}\": [");
    let (pos, _) = text.match_indices(&key).nth(nth).unwrap();
    let start = pos
        + key.len()
        + text[pos + key.len()..]
            .find(|c: char| c == '-' || c.is_ascii_digit())
            .unwrap();
    let len = text[start..].find([',', '\n', ']']).unwrap();
    let new = format!("{}{lit}{}", &text[..start], &text[start + len..]);
    std::fs::write(table(root, name), new).unwrap();
    (line_of(&text, start), token_before(&text, start))
}

#[test]
fn missing_dataroot() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("no-such-root");
    let e = err_text(&root, &no_maps());
    assert_contains(&e, &[&root.display().to_string(), "does not exist"]);
}

#[test]
fn unknown_version() {
    let tmp = mini_copy();
    let opts = LoadOptions {
        version: "v9.9-nope".into(),
        ..no_maps()
    };
    let e = err_text(tmp.path(), &opts);
    assert_contains(&e, &["v9.9-nope", "not found", MINI]);
}

#[test]
fn unknown_scene_name() {
    let tmp = mini_copy();
    let opts = LoadOptions {
        scenes: Some(vec!["scene-0103".into(), "scene-9999".into()]),
        ..no_maps()
    };
    let e = err_text(tmp.path(), &opts);
    assert_contains(&e, &["unknown scene name \"scene-9999\"", "scene.json"]);
}

#[test]
fn missing_table_files() {
    for name in TABLES {
        let tmp = mini_copy();
        let path = table(tmp.path(), name);
        std::fs::remove_file(&path).unwrap();
        let e = err_text(tmp.path(), &no_maps());
        assert_contains(
            &e,
            &["missing nuScenes table file", &path.display().to_string()],
        );
    }
    // map.json is read only with maps.
    let tmp = mini_copy();
    std::fs::remove_file(table(tmp.path(), "map.json")).unwrap();
    assert!(load_nuscenes(tmp.path(), &no_maps()).is_ok());
    let e = err_text(
        tmp.path(),
        &LoadOptions {
            load_maps: true,
            ..no_maps()
        },
    );
    assert_contains(&e, &["missing nuScenes table file", "map.json"]);
}

#[test]
fn truncated_sample_json() {
    let tmp = mini_copy();
    let text = read_text(tmp.path(), "sample.json");
    // Cut in the middle of a row's scene_token value.
    let cut = text[text.len() / 2..].find("\"scene_token\": \"").unwrap() + text.len() / 2 + 20;
    std::fs::write(table(tmp.path(), "sample.json"), &text[..cut]).unwrap();
    let line = line_of(&text, cut);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            "malformed JSON",
            "sample.json",
            &format!("at line {line} column"),
            "truncated",
        ],
    );
}

#[test]
fn nan_in_ego_pose() {
    let tmp = mini_copy();
    let (line, token) = replace_number(tmp.path(), "ego_pose.json", "translation", 100, "NaN");
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            "non-finite number (NaN) in",
            "ego_pose.json",
            &format!("at line {line} column 1"),
            &token,
        ],
    );
}

#[test]
fn infinities_in_annotations() {
    for lit in ["Infinity", "-Infinity"] {
        let tmp = mini_copy();
        let (line, token) =
            replace_number(tmp.path(), "sample_annotation.json", "rotation", 7, lit);
        let e = err_text(tmp.path(), &no_maps());
        assert_contains(
            &e,
            &[
                &format!("non-finite number ({lit}) in"),
                "sample_annotation.json",
                &format!("at line {line} column 1"),
                &token,
            ],
        );
    }
}

#[test]
fn overflowing_number_in_ego_pose() {
    let tmp = mini_copy();
    let (line, token) = replace_number(tmp.path(), "ego_pose.json", "rotation", 3, "1e999");
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            "non-finite number (1e999",
            "ego_pose.json",
            &format!("at line {line} column 1"),
            &token,
        ],
    );
}

/// Edit one row of a table as JSON values.
fn edit_row(
    root: &Path,
    name: &str,
    row: usize,
    edit: impl FnOnce(&mut serde_json::Map<String, Value>),
) -> String {
    let mut rows: Vec<Value> = serde_json::from_str(&read_text(root, name)).unwrap();
    let obj = rows[row].as_object_mut().unwrap();
    edit(obj);
    let token = obj["token"].as_str().unwrap().to_owned();
    std::fs::write(
        table(root, name),
        serde_json::to_string_pretty(&rows).unwrap(),
    )
    .unwrap();
    token
}

#[test]
fn dangling_ego_pose_token() {
    let tmp = mini_copy();
    let token = edit_row(tmp.path(), "sample_data.json", 500, |r| {
        r.insert("ego_pose_token".into(), json!("deadbeef"));
    });
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            "sample_data.json",
            &token,
            "ego_pose_token \"deadbeef\"",
            "ego_pose.json",
        ],
    );
}

#[test]
fn dangling_next_token() {
    let tmp = mini_copy();
    let token = edit_row(tmp.path(), "sample_data.json", 42, |r| {
        r.insert("next".into(), json!("feedface"));
    });
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &["sample_data.json", &token, "next \"feedface\""]);
}

#[test]
fn dangling_tokens_in_other_tables() {
    let cases: [(&str, usize, &str, &str); 5] = [
        (
            "sample_annotation.json",
            1234,
            "instance_token",
            "instance.json",
        ),
        ("sample_annotation.json", 99, "sample_token", "sample.json"),
        ("sample.json", 17, "scene_token", "scene.json"),
        ("scene.json", 3, "log_token", "log.json"),
        ("instance.json", 10, "category_token", "category.json"),
    ];
    for (name, row, field, target) in cases {
        let tmp = mini_copy();
        let token = edit_row(tmp.path(), name, row, |r| {
            r.insert(field.into(), json!("cafebabe"));
        });
        let e = err_text(tmp.path(), &no_maps());
        assert_contains(
            &e,
            &[name, &token, &format!("{field} \"cafebabe\""), target],
        );
    }
}

#[test]
fn missing_field_names_file_and_row() {
    let tmp = mini_copy();
    let token = edit_row(tmp.path(), "ego_pose.json", 5, |r| {
        r.remove("rotation");
    });
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &["ego_pose.json", "missing field `rotation`", &token, "line"],
    );
}

#[test]
fn absent_maps_folder_gives_no_map() {
    let tmp = mini_copy();
    let opts = LoadOptions {
        load_maps: true,
        scenes: Some(vec!["scene-0061".into()]),
        ..no_maps()
    };
    let logs = load_nuscenes(tmp.path(), &opts).unwrap();
    assert_eq!(logs.len(), 1);
    assert!(logs[0].map.is_none());
}

// ---------------------------------------------------------------------------------------------
// Synthetic tables: one LIDAR_TOP chain through two scenes, non-uniform sweep times, a camera.

const T0: i64 = 1_500_000_000_000_000;
const SPEED: f64 = 10.0;
const HEADING: f64 = std::f64::consts::FRAC_PI_6;

fn us(s: f64) -> i64 {
    T0 + (s * 1e6).round() as i64
}

fn pose_json(token: &str, t: f64) -> Value {
    let d = SPEED * t;
    json!({
        "token": token,
        "timestamp": us(t),
        "translation": [100.0 + d * HEADING.cos(), 200.0 + d * HEADING.sin(), 0.0],
        "rotation": [(HEADING / 2.0).cos(), 0.0, 0.0, (HEADING / 2.0).sin()],
    })
}

/// Tables by file name.
type Synth = BTreeMap<&'static str, Value>;

fn synthetic_tables() -> Synth {
    let mut t = Synth::new();
    t.insert(
        "scene.json",
        json!([
            {"token": "sceneB", "name": "scene-b", "description": "", "log_token": "log1", "nbr_samples": 2,
             "first_sample_token": "B0", "last_sample_token": "B1", "unknown_field": {"x": [1, 2]}},
            {"token": "sceneA", "name": "scene-a", "description": "", "log_token": "log1", "nbr_samples": 2,
             "first_sample_token": "A0", "last_sample_token": "A1"},
        ]),
    );
    t.insert(
        "log.json",
        json!([{"token": "log1", "location": "boston-seaport", "logfile": ""}]),
    );
    t.insert("map.json", json!([{"token": "m1", "log_tokens": ["log1"], "category": "semantic_prior", "filename": "maps/abc.png"}]));
    t.insert(
        "sample.json",
        json!([
            {"token": "A0", "timestamp": us(0.2), "scene_token": "sceneA", "prev": "", "next": "A1"},
            {"token": "A1", "timestamp": us(0.7), "scene_token": "sceneA", "prev": "A0", "next": ""},
            {"token": "B0", "timestamp": us(1.0), "scene_token": "sceneB", "prev": "", "next": "B1"},
            {"token": "B1", "timestamp": us(1.3), "scene_token": "sceneB", "prev": "B0", "next": ""},
        ]),
    );
    t.insert(
        "sensor.json",
        json!([
            {"token": "s-cam", "channel": "CAM_FRONT", "modality": "camera"},
            {"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        ]),
    );
    t.insert(
        "calibrated_sensor.json",
        json!([
            {"token": "c-cam", "sensor_token": "s-cam", "translation": [0, 0, 0], "rotation": [1, 0, 0, 0]},
            {"token": "c-lidar", "sensor_token": "s-lidar", "translation": [0, 0, 0], "rotation": [1, 0, 0, 0]},
        ]),
    );
    // (time s, sample, key frame): non-uniform steps, sweeps before the first key frame.
    let sweeps = [
        (0.00, "A0", false),
        (0.05, "A0", false),
        (0.20, "A0", true),
        (0.25, "A1", false),
        (0.40, "A1", false),
        (0.45, "A1", false),
        (0.70, "A1", true),
        (0.80, "B0", false),
        (0.85, "B0", false),
        (1.00, "B0", true),
        (1.10, "B1", false),
        (1.30, "B1", true),
    ];
    let n = sweeps.len();
    let mut sd = Vec::new();
    let mut ep = Vec::new();
    for (i, &(time, sample, kf)) in sweeps.iter().enumerate() {
        sd.push(json!({
            "token": format!("L{i}"), "sample_token": sample, "ego_pose_token": format!("E{i}"),
            "calibrated_sensor_token": "c-lidar", "timestamp": us(time), "is_key_frame": kf,
            "fileformat": "pcd", "filename": "",
            "prev": if i == 0 { String::new() } else { format!("L{}", i - 1) },
            "next": if i + 1 == n { String::new() } else { format!("L{}", i + 1) },
        }));
        ep.push(pose_json(&format!("E{i}"), time));
    }
    // A camera with its own chain and absurd poses, which must not be used.
    for (i, (time, sample)) in [(0.2, "A0"), (1.0, "B0")].into_iter().enumerate() {
        sd.push(json!({
            "token": format!("C{i}"), "sample_token": sample, "ego_pose_token": format!("EC{i}"),
            "calibrated_sensor_token": "c-cam", "timestamp": us(time), "is_key_frame": true,
            "prev": if i == 0 { "" } else { "C0" }, "next": if i == 0 { "C1" } else { "" },
        }));
        ep.push(json!({"token": format!("EC{i}"), "timestamp": us(time), "translation": [1e6, 1e6, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}));
    }
    sd.reverse(); // row order must not matter
    ep.reverse();
    t.insert("sample_data.json", Value::Array(sd));
    t.insert("ego_pose.json", Value::Array(ep));
    t.insert(
        "category.json",
        json!([
            {"token": "cat-car", "name": "vehicle.car", "description": ""},
            {"token": "cat-ped", "name": "human.pedestrian.adult", "description": ""},
        ]),
    );
    t.insert(
        "instance.json",
        json!([
            {"token": "i-car", "category_token": "cat-car", "nbr_annotations": 2},
            {"token": "i-ped", "category_token": "cat-ped", "nbr_annotations": 2},
        ]),
    );
    let ann = |token: &str, sample: &str, inst: &str, x: f64, size: [f64; 3]| {
        json!({"token": token, "sample_token": sample, "instance_token": inst,
               "translation": [x, 5.0, 1.0], "size": size, "rotation": [1.0, 0.0, 0.0, 0.0],
               "prev": "", "next": ""})
    };
    t.insert(
        "sample_annotation.json",
        json!([
            ann("a2", "A1", "i-car", 12.0, [1.9, 4.6, 1.7]),
            ann("a1", "A0", "i-car", 10.0, [1.8, 4.5, 1.6]),
            ann("a3", "B0", "i-ped", 1.0, [0.6, 0.7, 1.8]),
            ann("a4", "B1", "i-ped", 1.5, [0.6, 0.7, 1.8]),
        ]),
    );
    t
}

fn write_synthetic(tables: &Synth) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(MINI);
    std::fs::create_dir(&dir).unwrap();
    for (name, value) in tables {
        std::fs::write(dir.join(name), serde_json::to_string_pretty(value).unwrap()).unwrap();
    }
    tmp
}

#[test]
fn synthetic_chain_split_by_scene_and_speed_over_time() {
    let tmp = write_synthetic(&synthetic_tables());
    let logs = load_nuscenes(
        tmp.path(),
        &LoadOptions {
            load_maps: true,
            ..no_maps()
        },
    )
    .unwrap();
    let names: Vec<&str> = logs.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(names, ["scene-a", "scene-b"]);
    let (a, b) = (&logs[0], &logs[1]);
    assert_eq!(a.token, "sceneA");
    assert_eq!(a.location, "boston-seaport");
    assert!(
        a.map.is_none(),
        "a real download's map.json names PNG masks; no GeoJSON here"
    );

    let times = |l: &DrivingLog| l.ego.iter().map(|e| e.t_us).collect::<Vec<_>>();
    assert_eq!(times(a), [0.0, 0.05, 0.2, 0.25, 0.4, 0.45, 0.7].map(us));
    assert_eq!(times(b), [0.8, 0.85, 1.0, 1.1, 1.3].map(us));
    assert_eq!(a.keyframes, [2, 6]);
    assert_eq!(b.keyframes, [2, 4]);
    for e in a.ego.iter().chain(&b.ego) {
        // Steps of 0.05–0.25 s: only differences over time give the true speed everywhere.
        // (derive_ego_states works in absolute seconds, ~1.5e9 s here, so ~1e-5 relative.)
        assert!(
            (e.speed - SPEED).abs() < 1e-3,
            "speed {} at {}",
            e.speed,
            e.t_us
        );
        assert!(e.accel.abs() < 0.1 && e.yaw_rate.abs() < 1e-6, "{e:?}");
        assert!((e.pose.yaw - HEADING).abs() < 1e-12);
        assert!(e.pose.x < 1000.0, "camera pose used");
    }

    assert_eq!(a.agents.len(), 1);
    let car = &a.agents[0];
    assert_eq!(
        (car.id.as_str(), car.category.as_str(), car.class),
        ("i-car", "vehicle.car", AgentClass::Vehicle)
    );
    assert_eq!(
        car.size,
        [1.8, 4.5, 1.6],
        "size of the first annotation in time"
    );
    assert_eq!(
        car.poses.iter().map(|p| p.t_us).collect::<Vec<_>>(),
        [us(0.2), us(0.7)]
    );
    assert_eq!(
        car.poses.iter().map(|p| p.pose.x).collect::<Vec<_>>(),
        [10.0, 12.0]
    );
    assert_eq!(b.agents.len(), 1);
    assert_eq!(b.agents[0].class, AgentClass::Pedestrian);
}

#[test]
fn synthetic_scene_selection_stops_at_the_scene_boundary() {
    let tmp = write_synthetic(&synthetic_tables());
    let opts = LoadOptions {
        scenes: Some(vec!["scene-b".into()]),
        ..no_maps()
    };
    let logs = load_nuscenes(tmp.path(), &opts).unwrap();
    assert_eq!(logs.len(), 1);
    assert_eq!(logs[0].ego.len(), 5);
    assert_eq!(logs[0].keyframes, [2, 4]);
    let opts = LoadOptions {
        scenes: Some(vec!["scene-a".into()]),
        ..no_maps()
    };
    let logs = load_nuscenes(tmp.path(), &opts).unwrap();
    assert_eq!(logs[0].ego.len(), 7);
    assert_eq!(logs[0].agents.len(), 1);
}

#[test]
fn synthetic_time_going_back_is_an_error() {
    let mut t = synthetic_tables();
    for row in t.get_mut("ego_pose.json").unwrap().as_array_mut().unwrap() {
        if row["token"] == "E4" {
            row["timestamp"] = json!(us(0.1));
        }
    }
    let tmp = write_synthetic(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &["sample_data.json", "\"L4\"", "scene-a", "timestamp"]);
}

#[test]
fn synthetic_missing_lidar_channel_and_keyframe() {
    let mut t = synthetic_tables();
    t.insert("sensor.json", json!([{"token": "s-cam", "channel": "CAM_FRONT"}, {"token": "s-lidar", "channel": "LIDAR_FRONT"}]));
    let tmp = write_synthetic(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &["sensor.json", "LIDAR_TOP"]);

    let mut t = synthetic_tables();
    for row in t
        .get_mut("sample_data.json")
        .unwrap()
        .as_array_mut()
        .unwrap()
    {
        if row["token"] == "L9" {
            row["is_key_frame"] = json!(false);
        }
    }
    let tmp = write_synthetic(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &["sample_data.json", "\"B0\"", "scene-b", "key frame"]);
}

#[test]
fn synthetic_cycle_is_an_error() {
    let mut t = synthetic_tables();
    for row in t
        .get_mut("sample_data.json")
        .unwrap()
        .as_array_mut()
        .unwrap()
    {
        if row["token"] == "L0" {
            row["prev"] = json!("L2");
        }
    }
    let tmp = write_synthetic(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &["sample_data.json", "cycle", "scene-a"]);
}
