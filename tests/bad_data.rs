//! "No silent wrong results" in the data layer: tables that disagree with each other, finite
//! nonsense, byte-order marks. Each case asserts the error text (file, token, field, values).
//!
//! Most cases edit small synthetic tables built here (two scenes, 10 Hz lidar, 2 Hz samples);
//! the cases named in the issue also run on a copy of the real mini tables from
//! `NUSCENES_DATAROOT` (the tests panic when it is not set).

mod common;
use common::dataroot;

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{Value, json};
use sim_eval::data::types::DrivingLog;
use sim_eval::data::{LoadOptions, load_nuscenes};
use sim_eval::map::DrivableArea;

const MINI: &str = "v1.0-mini";
const T0: i64 = 1_600_000_000_000_000;
const BOM: &[u8] = b"\xEF\xBB\xBF";

fn no_maps() -> LoadOptions {
    LoadOptions {
        version: MINI.to_owned(),
        scenes: None,
        load_maps: false,
    }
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
// Synthetic tables.

/// Tables by file name.
type Tables = BTreeMap<&'static str, Value>;

const SCENES: [(&str, &str, i64); 2] = [("sc-a", "scene-a", 0), ("sc-b", "scene-b", 100_000_000)];

/// Two scenes of 1 s: samples at 0, 0.5, 1 s, lidar sweeps every 0.1 s (key frames at the
/// samples), the ego driving +x at 10 m/s, one car annotated at every sample of each scene.
fn synthetic() -> Tables {
    let mut t = Tables::new();
    let (mut scenes, mut samples, mut sd, mut ep, mut anns) =
        (vec![], vec![], vec![], vec![], vec![]);
    for (sc, name, off) in SCENES {
        let s_tok = |i: usize| format!("{sc}-s{i}");
        scenes.push(
            json!({"token": sc, "name": name, "log_token": "log-1", "nbr_samples": 3,
            "first_sample_token": s_tok(0), "last_sample_token": s_tok(2), "description": ""}),
        );
        for i in 0..3 {
            samples.push(
                json!({"token": s_tok(i), "timestamp": T0 + off + i as i64 * 500_000,
                "scene_token": sc,
                "prev": if i == 0 { String::new() } else { s_tok(i - 1) },
                "next": if i == 2 { String::new() } else { s_tok(i + 1) }}),
            );
            let a_tok = |i: usize| format!("{sc}-a{i}");
            anns.push(json!({"token": a_tok(i), "sample_token": s_tok(i),
                "instance_token": format!("{sc}-car"), "translation": [110.0 + 5.0 * i as f64, 205.0, 1.0],
                "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0],
                "prev": if i == 0 { String::new() } else { a_tok(i - 1) },
                "next": if i == 2 { String::new() } else { a_tok(i + 1) }}));
        }
        let l_tok = |i: usize| format!("{sc}-l{i}");
        for i in 0..=10usize {
            let t_us = T0 + off + i as i64 * 100_000;
            sd.push(
                json!({"token": l_tok(i), "sample_token": s_tok(i.div_ceil(5)),
                "ego_pose_token": format!("{sc}-e{i}"), "calibrated_sensor_token": "c-lidar",
                "timestamp": t_us, "is_key_frame": i % 5 == 0,
                "prev": if i == 0 { String::new() } else { l_tok(i - 1) },
                "next": if i == 10 { String::new() } else { l_tok(i + 1) }}),
            );
            ep.push(json!({"token": format!("{sc}-e{i}"), "timestamp": t_us,
                "translation": [100.0 + i as f64, 200.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}));
        }
        // A camera key frame per scene, whose ego pose is never used.
        sd.push(
            json!({"token": format!("{sc}-cam"), "sample_token": s_tok(0),
            "ego_pose_token": format!("{sc}-ecam"), "calibrated_sensor_token": "c-cam",
            "timestamp": T0 + off, "is_key_frame": true, "prev": "", "next": ""}),
        );
        ep.push(json!({"token": format!("{sc}-ecam"), "timestamp": T0 + off,
            "translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}));
    }
    t.insert("scene.json", Value::Array(scenes));
    t.insert("sample.json", Value::Array(samples));
    t.insert("sample_data.json", Value::Array(sd));
    t.insert("ego_pose.json", Value::Array(ep));
    t.insert("sample_annotation.json", Value::Array(anns));
    t.insert(
        "log.json",
        json!([{"token": "log-1", "location": "boston-seaport", "logfile": ""}]),
    );
    t.insert(
        "map.json",
        json!([{"token": "m-1", "log_tokens": ["log-1"], "filename": "maps/m.png"}]),
    );
    t.insert(
        "sensor.json",
        json!([{"token": "s-lidar", "channel": "LIDAR_TOP"},
        {"token": "s-cam", "channel": "CAM_FRONT"}]),
    );
    t.insert(
        "calibrated_sensor.json",
        json!([{"token": "c-lidar", "sensor_token": "s-lidar"},
        {"token": "c-cam", "sensor_token": "s-cam"}]),
    );
    t.insert(
        "category.json",
        json!([{"token": "cat-car", "name": "vehicle.car"}]),
    );
    t.insert(
        "instance.json",
        json!([{"token": "sc-a-car", "category_token": "cat-car"},
        {"token": "sc-b-car", "category_token": "cat-car"}]),
    );
    t
}

fn write(tables: &Tables) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(MINI);
    std::fs::create_dir(&dir).unwrap();
    for (name, value) in tables {
        std::fs::write(dir.join(name), serde_json::to_string_pretty(value).unwrap()).unwrap();
    }
    tmp
}

/// Edit the row with `token` of table `name`.
fn edit(
    t: &mut Tables,
    name: &str,
    token: &str,
    f: impl FnOnce(&mut serde_json::Map<String, Value>),
) {
    let rows = t.get_mut(name).unwrap().as_array_mut().unwrap();
    let row = rows.iter_mut().find(|r| r["token"] == token).unwrap();
    f(row.as_object_mut().unwrap());
}

fn synthetic_err(t: &Tables) -> String {
    let tmp = write(t);
    err_text(tmp.path(), &no_maps())
}

fn table_path(root: &Path, name: &str) -> String {
    root.join(MINI).join(name).display().to_string()
}

#[test]
fn synthetic_tables_load() {
    let tmp = write(&synthetic());
    let logs = load_nuscenes(tmp.path(), &no_maps()).unwrap();
    assert_eq!(logs.len(), 2);
    for l in &logs {
        assert_eq!(l.ego.len(), 11);
        assert_eq!(l.keyframes, [0, 5, 10]);
        assert_eq!(l.agents.len(), 1);
        assert_eq!(l.agents[0].poses.len(), 3);
        assert!(
            l.ego.iter().all(|e| (e.speed - 10.0).abs() < 1e-6),
            "{:?}",
            l.ego
        );
    }
}

// --- sample chain.

#[test]
fn reversed_sample_times_are_an_error() {
    let mut t = synthetic();
    for (tok, ts) in [("sc-a-s0", T0 + 1_000_000), ("sc-a-s2", T0)] {
        edit(&mut t, "sample.json", tok, |r| r["timestamp"] = json!(ts));
    }
    let e = synthetic_err(&t);
    assert_contains(
        &e,
        &[
            "sample.json",
            "scene-a",
            &format!("row \"sc-a-s1\" (timestamp {})", T0 + 500_000),
            &format!("follows row \"sc-a-s0\" (timestamp {})", T0 + 1_000_000),
            "strictly increase",
        ],
    );
}

#[test]
fn broken_sample_chains_are_errors() {
    // A sample of the scene that the chain does not reach.
    let mut t = synthetic();
    edit(&mut t, "sample.json", "sc-a-s1", |r| r["next"] = json!(""));
    edit(&mut t, "scene.json", "sc-a", |r| {
        r["last_sample_token"] = json!("sc-a-s1")
    });
    let e = synthetic_err(&t);
    assert_contains(
        &e,
        &[
            "sample.json",
            "row \"sc-a-s2\" belongs to scene scene-a but is not on its sample chain",
            "2 of its 3",
        ],
    );

    // last_sample_token disagrees with the chain.
    let mut t = synthetic();
    edit(&mut t, "scene.json", "sc-b", |r| {
        r["last_sample_token"] = json!("sc-b-s1")
    });
    let e = synthetic_err(&t);
    assert_contains(
        &e,
        &[
            "scene.json",
            "\"sc-b\"",
            "last_sample_token is \"sc-b-s1\"",
            "ends at \"sc-b-s2\"",
        ],
    );

    // A next that leaves the scene, a dangling next, a prev that does not point back.
    let mut t = synthetic();
    edit(&mut t, "sample.json", "sc-a-s2", |r| {
        r["next"] = json!("sc-b-s0")
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample.json row \"sc-a-s2\"",
            "next \"sc-b-s0\" belongs to scene scene-b",
        ],
    );
    let mut t = synthetic();
    edit(&mut t, "sample.json", "sc-a-s1", |r| {
        r["next"] = json!("nope")
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample.json row \"sc-a-s1\"",
            "next \"nope\" is not in sample.json",
        ],
    );
    let mut t = synthetic();
    edit(&mut t, "sample.json", "sc-a-s2", |r| {
        r["prev"] = json!("sc-a-s0")
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample.json row \"sc-a-s2\"",
            "prev is \"sc-a-s0\"",
            "next of \"sc-a-s1\"",
        ],
    );

    // Two rows with one token.
    let mut t = synthetic();
    let dup = t["sample.json"][1].clone();
    t.get_mut("sample.json")
        .unwrap()
        .as_array_mut()
        .unwrap()
        .push(dup);
    assert_contains(
        &synthetic_err(&t),
        &["sample.json", "token \"sc-a-s1\" appears in two rows"],
    );
}

// --- samples against ego poses.

#[test]
fn samples_shifted_against_ego_poses_are_an_error() {
    let mut t = synthetic();
    for i in 0..3 {
        edit(&mut t, "sample.json", &format!("sc-b-s{i}"), |r| {
            r["timestamp"] = json!(T0 + 100_000_000 + i * 500_000 + 30_000_000)
        });
    }
    let e = synthetic_err(&t);
    assert_contains(
        &e,
        &[
            &format!(
                "sample.json row \"sc-b-s0\" (timestamp {})",
                T0 + 130_000_000
            ),
            &format!(
                "ego_pose.json row \"sc-b-e0\" (timestamp {})",
                T0 + 100_000_000
            ),
            "key frame \"sc-b-l0\"",
            "30000000 µs apart",
            "within 50 ms",
        ],
    );
    // 50 ms is accepted, 50.001 ms is not.
    for (shift, ok) in [(50_000, true), (50_001, false)] {
        let mut t = synthetic();
        edit(&mut t, "sample.json", "sc-a-s1", |r| {
            r["timestamp"] = json!(T0 + 500_000 + shift)
        });
        let tmp = write(&t);
        assert_eq!(
            load_nuscenes(tmp.path(), &no_maps()).is_ok(),
            ok,
            "shift {shift} µs"
        );
    }
}

#[test]
fn key_frames_must_match_samples_one_to_one() {
    // A sample whose key frame is missing.
    let mut t = synthetic();
    edit(&mut t, "sample_data.json", "sc-a-l5", |r| {
        r["is_key_frame"] = json!(false)
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample_data.json",
            "no LIDAR_TOP key frame for sample \"sc-a-s1\" of scene scene-a",
        ],
    );
    // A second key frame for one sample.
    let mut t = synthetic();
    edit(&mut t, "sample_data.json", "sc-a-l4", |r| {
        r["is_key_frame"] = json!(true)
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample_data.json row \"sc-a-l5\" of scene scene-a",
            "second LIDAR_TOP key frame of sample \"sc-a-s1\"",
            "the first is \"sc-a-l4\"",
        ],
    );
}

#[test]
fn extreme_ego_timestamps_are_refused_not_wrapped() {
    let mut t = synthetic();
    edit(&mut t, "ego_pose.json", "sc-a-e3", |r| {
        r["timestamp"] = json!(-i64::MAX)
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "ego_pose.json",
            "row \"sc-a-e3\"",
            "field `timestamp` = -9223372036854775807",
            "2^61",
        ],
    );
    // One past i64::MAX does not parse as an i64.
    let tmp = write(&synthetic());
    let p = tmp.path().join(MINI).join("ego_pose.json");
    let text = std::fs::read_to_string(&p).unwrap();
    let at = text.find(&(T0 + 300_000).to_string()).unwrap();
    let text = format!("{}9223372036854775808{}", &text[..at], &text[at + 16..]);
    std::fs::write(&p, text).unwrap();
    assert_contains(
        &err_text(tmp.path(), &no_maps()),
        &[
            "ego_pose.json",
            "invalid value",
            "9223372036854775808",
            "i64",
        ],
    );
}

// --- annotations.

#[test]
fn annotation_chains_are_checked() {
    let cases: [(&str, &str, Value, &[&str]); 5] = [
        // next leads back in time
        (
            "sc-a-a2",
            "next",
            json!("sc-a-a0"),
            &[
                "is the next of row \"sc-a-a2\"",
                "but not later",
                "timestamp",
            ],
        ),
        // next in another scene
        (
            "sc-a-a2",
            "next",
            json!("sc-b-a0"),
            &["row \"sc-a-a2\" (scene scene-a): next \"sc-b-a0\" belongs to scene scene-b"],
        ),
        // dangling prev
        (
            "sc-b-a0",
            "prev",
            json!("zzz"),
            &["row \"sc-b-a0\": prev \"zzz\" is not an annotation of scene scene-b"],
        ),
        // prev does not answer next
        (
            "sc-a-a1",
            "prev",
            json!(""),
            &["row \"sc-a-a0\": next is \"sc-a-a1\", but that row's prev is \"\""],
        ),
        // a link to another instance
        (
            "sc-a-a1",
            "instance_token",
            json!("sc-x-car"),
            &[
                "row \"sc-a-a0\" (instance \"sc-a-car\"): next \"sc-a-a1\" annotates another instance (\"sc-x-car\")",
            ],
        ),
    ];
    for (tok, field, value, parts) in cases {
        let mut t = synthetic();
        t.get_mut("instance.json")
            .unwrap()
            .as_array_mut()
            .unwrap()
            .push(json!({"token": "sc-x-car", "category_token": "cat-car"}));
        edit(&mut t, "sample_annotation.json", tok, |r| r[field] = value);
        let e = synthetic_err(&t);
        assert_contains(&e, &["sample_annotation.json"]);
        assert_contains(&e, parts);
    }
    // With the times: the next row's sample is earlier.
    let mut t = synthetic();
    edit(&mut t, "sample_annotation.json", "sc-a-a2", |r| {
        r["next"] = json!("sc-a-a0")
    });
    edit(&mut t, "sample_annotation.json", "sc-a-a0", |r| {
        r["prev"] = json!("sc-a-a2")
    });
    let e = synthetic_err(&t);
    assert_contains(
        &e,
        &[&format!(
            "row \"sc-a-a0\" (sample \"sc-a-s0\", timestamp {T0}) is the next of row \"sc-a-a2\" (sample \"sc-a-s2\", timestamp {})",
            T0 + 1_000_000
        )],
    );
}

#[test]
fn an_instance_lives_in_one_scene_with_one_annotation_per_sample() {
    let mut t = synthetic();
    edit(&mut t, "sample_annotation.json", "sc-b-a0", |r| {
        r["instance_token"] = json!("sc-a-car");
        r["next"] = json!("");
    });
    edit(&mut t, "sample_annotation.json", "sc-b-a1", |r| {
        r["prev"] = json!("")
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample_annotation.json row \"sc-b-a0\"",
            "instance \"sc-a-car\" is annotated in scene scene-a (row \"sc-a-a0\") and in scene scene-b",
        ],
    );

    let mut t = synthetic();
    edit(&mut t, "sample_annotation.json", "sc-a-a2", |r| {
        r["sample_token"] = json!("sc-a-s1");
        r["prev"] = json!("");
    });
    edit(&mut t, "sample_annotation.json", "sc-a-a1", |r| {
        r["next"] = json!("")
    });
    assert_contains(
        &synthetic_err(&t),
        &[
            "sample_annotation.json: rows \"sc-a-a1\" and \"sc-a-a2\" both annotate instance \"sc-a-car\"",
            &format!("at time {}", T0 + 500_000),
        ],
    );
}

// --- physical ranges.

#[test]
fn finite_nonsense_is_refused_with_file_token_field_and_value() {
    let cases: [(&str, &str, &str, Value, &str); 8] = [
        (
            "ego_pose.json",
            "sc-a-e4",
            "translation",
            json!([1e300, 200.0, 0.0]),
            "field `translation` = [1e300, 200.0, 0.0] is outside the physical range",
        ),
        (
            "ego_pose.json",
            "sc-a-e4",
            "translation",
            json!([100.0, -1.0000001e7, 0.0]),
            "±1e7 m",
        ),
        (
            "ego_pose.json",
            "sc-b-e0",
            "rotation",
            json!([0.0, 0.0, 0.0, 0.0]),
            "field `rotation` = [0.0, 0.0, 0.0, 0.0] is not a unit quaternion (norm 0",
        ),
        (
            "ego_pose.json",
            "sc-b-e0",
            "rotation",
            json!([1.0011, 0.0, 0.0, 0.0]),
            "is not a unit quaternion (norm 1.001",
        ),
        (
            "sample_annotation.json",
            "sc-a-a1",
            "size",
            json!([1.9, -4.5, 1.6]),
            "field `size` = [1.9, -4.5, 1.6] is outside the physical range: box sizes must be > 0 and < 50 m",
        ),
        (
            "sample_annotation.json",
            "sc-a-a1",
            "size",
            json!([1.9, 50.0, 1.6]),
            "field `size` = [1.9, 50.0, 1.6]",
        ),
        (
            "sample_annotation.json",
            "sc-a-a1",
            "rotation",
            json!([0.0, 0.0, 0.0, 0.0]),
            "field `rotation` = [0.0, 0.0, 0.0, 0.0] is not a unit quaternion",
        ),
        (
            "sample_annotation.json",
            "sc-b-a2",
            "translation",
            json!([5.0, 1e8, 0.0]),
            "field `translation` = [5.0, 100000000.0, 0.0] is outside",
        ),
    ];
    for (name, tok, field, value, part) in cases {
        let mut t = synthetic();
        edit(&mut t, name, tok, |r| r[field] = value);
        let tmp = write(&t);
        let e = err_text(tmp.path(), &no_maps());
        assert_contains(
            &e,
            &[&table_path(tmp.path(), name), &format!("row {tok:?}"), part],
        );
    }
    // Within the tolerance and the ranges: accepted.
    let mut t = synthetic();
    edit(&mut t, "ego_pose.json", "sc-b-e0", |r| {
        r["rotation"] = json!([1.0009, 0.0, 0.0, 0.0])
    });
    edit(&mut t, "ego_pose.json", "sc-a-e4", |r| {
        r["translation"] = json!([-1e7, 1e7, 0.0])
    });
    edit(&mut t, "sample_annotation.json", "sc-a-a1", |r| {
        r["size"] = json!([0.01, 49.99, 1.0])
    });
    let tmp = write(&t);
    assert!(load_nuscenes(tmp.path(), &no_maps()).is_ok());
    // Unused rows (a camera's ego pose) are not checked.
    let mut t = synthetic();
    edit(&mut t, "ego_pose.json", "sc-a-ecam", |r| {
        r["rotation"] = json!([0.0, 0.0, 0.0, 0.0])
    });
    let tmp = write(&t);
    assert!(load_nuscenes(tmp.path(), &no_maps()).is_ok());
}

const SQUARE: &str = r#"{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
  "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [50, 0], [50, 50], [0, 50], [0, 0]]]}}]}"#;

#[test]
fn geojson_coordinates_have_a_physical_range() {
    let huge = SQUARE.replace("[50, 50]", "[1e308, -1e308]");
    let e = format!(
        "{:#}",
        DrivableArea::from_geojson_str(&huge, "big.geojson").unwrap_err()
    );
    assert_contains(
        &e,
        &[
            "big.geojson",
            "$.features[0].geometry.coordinates[0][2]",
            "[1e308, -1e308] is outside the physical range",
            "±1e7 m",
        ],
    );
    let edge = SQUARE.replace("[50, 50]", "[1e7, -1e7]");
    assert!(DrivableArea::from_geojson_str(&edge, "edge.geojson").is_ok());
}

// --- byte-order marks.

#[test]
fn a_utf8_bom_is_skipped_in_tables_and_geojson() {
    let plain = write(&synthetic());
    let with_bom = write(&synthetic());
    for name in synthetic().keys() {
        let p = with_bom.path().join(MINI).join(name);
        let text = std::fs::read(&p).unwrap();
        std::fs::write(&p, [BOM, &text].concat()).unwrap();
    }
    let a = load_nuscenes(plain.path(), &no_maps()).unwrap();
    let b = load_nuscenes(with_bom.path(), &no_maps()).unwrap();
    assert_same_logs(&a, &b);

    let area = DrivableArea::from_geojson_str(&format!("\u{feff}{SQUARE}"), "bom.geojson").unwrap();
    assert!(area.contains([25.0, 25.0]) && !area.contains([75.0, 25.0]));
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("bom.geojson");
    std::fs::write(&p, [BOM, SQUARE.as_bytes()].concat()).unwrap();
    assert!(DrivableArea::load(&p).unwrap().contains([25.0, 25.0]));
    // Errors after a BOM still give positions as an editor shows them.
    let e = format!(
        "{:#}",
        DrivableArea::from_geojson_str("\u{feff}{\"type\": x}", "b.geojson").unwrap_err()
    );
    assert_contains(&e, &["b.geojson", "line 1, column 10"]);
}

#[test]
fn a_utf16_bom_is_a_clear_error() {
    let tmp = write(&synthetic());
    let p = tmp.path().join(MINI).join("scene.json");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut utf16 = vec![0xFF, 0xFE];
    for u in text.encode_utf16() {
        utf16.extend(u.to_le_bytes());
    }
    std::fs::write(&p, utf16).unwrap();
    assert_contains(
        &err_text(tmp.path(), &no_maps()),
        &[
            &p.display().to_string(),
            "UTF-16 byte-order mark",
            "must be UTF-8",
        ],
    );
}

fn assert_same_logs(a: &[DrivingLog], b: &[DrivingLog]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(
            (&x.name, &x.token, &x.location),
            (&y.name, &y.token, &y.location)
        );
        assert_eq!(x.ego, y.ego, "{}", x.name);
        assert_eq!(x.keyframes, y.keyframes, "{}", x.name);
        assert_eq!(x.agents, y.agents, "{}", x.name);
    }
}

// ---------------------------------------------------------------------------------------------
// The issue's cases on the real mini tables.

/// The mini tables as JSON values (read once per test).
fn mini_tables() -> BTreeMap<String, Value> {
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(dataroot().join(MINI)).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".json") {
            out.insert(
                name,
                serde_json::from_slice(&std::fs::read(entry.path()).unwrap()).unwrap(),
            );
        }
    }
    out
}

fn write_mini(tables: &BTreeMap<String, Value>) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(MINI);
    std::fs::create_dir(&dir).unwrap();
    for (name, value) in tables {
        std::fs::write(dir.join(name), serde_json::to_vec(value).unwrap()).unwrap();
    }
    tmp
}

/// The sample rows of scene `name` in chain order (indices into sample.json).
fn mini_scene_samples(t: &BTreeMap<String, Value>, name: &str) -> Vec<usize> {
    let scene = t["scene.json"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap();
    let samples = t["sample.json"].as_array().unwrap();
    let mut out = Vec::new();
    let mut tok = scene["first_sample_token"].as_str().unwrap().to_owned();
    while !tok.is_empty() {
        let i = samples
            .iter()
            .position(|s| s["token"] == tok.as_str())
            .unwrap();
        out.push(i);
        tok = samples[i]["next"].as_str().unwrap().to_owned();
    }
    out
}

#[test]
fn mini_reversed_sample_times() {
    let mut t = mini_tables();
    let chain = mini_scene_samples(&t, "scene-0103");
    let times: Vec<Value> = chain
        .iter()
        .map(|&i| t["sample.json"][i]["timestamp"].clone())
        .collect();
    let rows = t.get_mut("sample.json").unwrap();
    for (&i, ts) in chain.iter().zip(times.iter().rev()) {
        rows[i]["timestamp"] = ts.clone();
    }
    let (first, second) = (&rows[chain[0]], &rows[chain[1]]);
    let parts = [
        "sample.json".to_owned(),
        "scene-0103".to_owned(),
        format!(
            "row {} (timestamp {})",
            second["token"], second["timestamp"]
        ),
        format!(
            "follows row {} (timestamp {})",
            first["token"], first["timestamp"]
        ),
        "strictly increase".to_owned(),
    ];
    let tmp = write_mini(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(&e, &parts.iter().map(String::as_str).collect::<Vec<_>>());
}

#[test]
fn mini_samples_shifted_30_s() {
    let mut t = mini_tables();
    let chain = mini_scene_samples(&t, "scene-0916");
    let rows = t.get_mut("sample.json").unwrap();
    for &i in &chain {
        let ts = rows[i]["timestamp"].as_i64().unwrap();
        rows[i]["timestamp"] = json!(ts + 30_000_000);
    }
    let first = rows[chain[0]].clone();
    let tmp = write_mini(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            &format!(
                "sample.json row {} (timestamp {})",
                first["token"], first["timestamp"]
            ),
            &format!(
                "(timestamp {})",
                first["timestamp"].as_i64().unwrap() - 30_000_000
            ),
            "ego_pose.json row",
            "30000000 µs apart",
        ],
    );
}

#[test]
fn mini_ego_timestamp_near_i64_min() {
    let mut t = mini_tables();
    // The ego pose of the 100th LIDAR_TOP sweep (most ego poses belong to cameras and radars).
    let sensor = t["sensor.json"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["channel"] == "LIDAR_TOP")
        .unwrap()["token"]
        .clone();
    let calibs: Vec<Value> = t["calibrated_sensor.json"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["sensor_token"] == sensor)
        .map(|c| c["token"].clone())
        .collect();
    let sweep = t["sample_data.json"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| calibs.contains(&r["calibrated_sensor_token"]))
        .nth(100)
        .unwrap();
    let tok = sweep["ego_pose_token"].clone();
    let rows = t.get_mut("ego_pose.json").unwrap().as_array_mut().unwrap();
    let row = rows.iter_mut().find(|r| r["token"] == tok).unwrap();
    row["timestamp"] = json!(-i64::MAX);
    let tmp = write_mini(&t);
    let e = err_text(tmp.path(), &no_maps());
    assert_contains(
        &e,
        &[
            "ego_pose.json",
            &format!("row {tok}"),
            "field `timestamp` = -9223372036854775807",
            "outside the accepted range",
        ],
    );
}

#[test]
fn mini_with_bom_on_every_table_loads_the_same_logs() {
    let root = dataroot();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(MINI);
    std::fs::create_dir(&dir).unwrap();
    for entry in std::fs::read_dir(root.join(MINI)).unwrap() {
        let entry = entry.unwrap();
        std::fs::write(
            dir.join(entry.file_name()),
            [BOM, &std::fs::read(entry.path()).unwrap()].concat(),
        )
        .unwrap();
    }
    let a = load_nuscenes(&root, &no_maps()).unwrap();
    let b = load_nuscenes(tmp.path(), &no_maps()).unwrap();
    assert_eq!(a.len(), 10);
    assert_same_logs(&a, &b);
}
