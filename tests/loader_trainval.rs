//! The fast path of the nuScenes loader against the reference loader (the serde_json one that
//! `load_nuscenes` used before; it is now its fallback).
//!
//! * On the mini tables, the fast path must take the data (not decline) and give the
//!   reference's logs, every field compared (floats by their bits), with any number of
//!   threads, with and without maps, for scene selections.
//! * The reference itself is pinned by digests of its logs committed here, computed by the
//!   loader as it was before the fast path existed (so a change to either path shows).
//! * Seeded mutations of the mini tables: where the fast path loads, the reference loads the
//!   same; `load_nuscenes` always gives what the reference gives (the same logs or the same
//!   error message).
//! * With `SIM_EVAL_TRAINVAL_ROOT` naming a root that holds `v1.0-trainval/` (e.g. the
//!   synthetic one from python/make_synthetic_trainval.py), the trainval logs' digest.
//!
//! Needs `NUSCENES_DATAROOT` (the folder that holds v1.0-mini/ and maps/).

mod common;
use common::dataroot;

use std::path::Path;
use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use sim_eval::data::nuscenes::{
    FastLoad, load_nuscenes_fast, load_nuscenes_reference, log_digest, logs_digest,
};
use sim_eval::data::types::DrivingLog;
use sim_eval::data::{LoadOptions, load_nuscenes};

/// `logs_digest` of the ten mini scenes with maps, from the reference loader (first recorded
/// at commit 88e68e3 before the fast path existed; re-recorded after `wrap_angle` began to
/// return in-range angles bit for bit, which changes the yaw bits of some ego poses).
const MINI_DIGEST_WITH_MAPS: &str =
    "1ba536cd3da4bda8180335ef1038f4ab00149b68581270e98b7be6a4de062f1b";

/// The same for the synthetic v1.0-trainval root made by `python/make_synthetic_trainval.py
/// --seed 0` from the mini tables (`sim-eval-bench --load-only /work/synthetic-trainval
/// v1.0-trainval`: 850 scenes, 334,196 ego states, 1,166,187 annotations; re-recorded with the
/// mini digest).
const SYNTHETIC_TRAINVAL_DIGEST: &str =
    "7be95d9037bac05e0dbca44b3f5c05941a9b478aaca90662015da9c28dab1b44";

fn opts(load_maps: bool, scenes: Option<&[&str]>) -> LoadOptions {
    LoadOptions {
        version: "v1.0-mini".into(),
        scenes: scenes.map(|s| s.iter().map(|n| n.to_string()).collect()),
        load_maps,
    }
}

fn fast(root: &Path, o: &LoadOptions, threads: usize) -> Vec<DrivingLog> {
    match load_nuscenes_fast(root, o, threads).expect("the maps load") {
        FastLoad::Loaded(logs) => logs,
        FastLoad::Declined(why) => panic!("the fast path declined valid tables: {why}"),
    }
}

/// Every field of every log equal, floats by their bits; maps shared the same way.
fn assert_same_logs(a: &[DrivingLog], b: &[DrivingLog], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: number of logs");
    let bits = |v: f64| v.to_bits();
    for (x, y) in a.iter().zip(b) {
        let at = format!("{what}: {}", x.name);
        assert_eq!(
            (&x.name, &x.token, &x.location),
            (&y.name, &y.token, &y.location),
            "{at}"
        );
        assert_eq!(x.ego.len(), y.ego.len(), "{at}: ego states");
        for (i, (e, f)) in x.ego.iter().zip(&y.ego).enumerate() {
            let k = |e: &sim_eval::data::types::EgoState| {
                (
                    e.t_us,
                    [e.pose.x, e.pose.y, e.pose.yaw, e.speed, e.accel, e.yaw_rate].map(bits),
                )
            };
            assert_eq!(k(e), k(f), "{at}: ego state {i}");
        }
        assert_eq!(x.keyframes, y.keyframes, "{at}: keyframes");
        assert_eq!(x.agents.len(), y.agents.len(), "{at}: agents");
        for (p, q) in x.agents.iter().zip(&y.agents) {
            assert_eq!(
                (&p.id, &p.category, p.class, p.size.map(bits)),
                (&q.id, &q.category, q.class, q.size.map(bits)),
                "{at}: agent"
            );
            let poses = |t: &sim_eval::data::types::AgentTrack| -> Vec<(i64, [u64; 3])> {
                t.poses
                    .iter()
                    .map(|p| (p.t_us, [p.pose.x, p.pose.y, p.pose.yaw].map(bits)))
                    .collect()
            };
            assert_eq!(poses(p), poses(q), "{at}: poses of agent {}", p.id);
        }
        match (&x.map, &y.map) {
            (None, None) => {}
            (Some(m), Some(n)) => assert_eq!(
                (m.name(), m.num_edges(), m.polygons().len()),
                (n.name(), n.num_edges(), n.polygons().len()),
                "{at}: map"
            ),
            _ => panic!("{at}: a map on one side only"),
        }
        assert_eq!(x.lanes.is_some(), y.lanes.is_some(), "{at}: lanes");
        assert_eq!(log_digest(x), log_digest(y), "{at}: digest");
    }
    // Logs of one location share one map on both sides.
    for (i, j) in (0..a.len()).flat_map(|i| (0..a.len()).map(move |j| (i, j))) {
        let shared = |l: &[DrivingLog]| match (&l[i].map, &l[j].map) {
            (Some(m), Some(n)) => Arc::ptr_eq(m, n),
            _ => false,
        };
        assert_eq!(
            shared(a),
            shared(b),
            "{what}: map sharing of logs {i} and {j}"
        );
    }
}

#[test]
fn fast_path_takes_the_mini_tables_and_gives_the_reference_logs() {
    let root = dataroot();
    for load_maps in [false, true] {
        let o = opts(load_maps, None);
        let reference = load_nuscenes_reference(&root, &o).unwrap();
        assert_eq!(reference.len(), 10);
        for threads in [1, 2, 3, 8] {
            let logs = fast(&root, &o, threads);
            assert_same_logs(
                &logs,
                &reference,
                &format!("maps {load_maps}, {threads} threads"),
            );
        }
        assert_same_logs(
            &load_nuscenes(&root, &o).unwrap(),
            &reference,
            "load_nuscenes",
        );
    }
}

#[test]
fn the_reference_gives_the_committed_digest() {
    let root = dataroot();
    let logs = load_nuscenes_reference(&root, &opts(true, None)).unwrap();
    assert_eq!(logs_digest(&logs), MINI_DIGEST_WITH_MAPS);
    assert_eq!(
        logs_digest(&load_nuscenes(&root, &opts(true, None)).unwrap()),
        MINI_DIGEST_WITH_MAPS
    );
    // The digest sees a one-bit change of one ego state.
    let mut changed = logs.clone();
    changed[3].ego[7].speed = f64::from_bits(changed[3].ego[7].speed.to_bits() ^ 1);
    assert_ne!(logs_digest(&changed), MINI_DIGEST_WITH_MAPS);
}

#[test]
fn fast_path_scene_selections_match_the_reference() {
    let root = dataroot();
    for names in [
        &["scene-0103"][..],
        &["scene-1100", "scene-0061", "scene-0103", "scene-0061"][..],
        &["scene-0916", "scene-0553"][..],
    ] {
        let o = opts(false, Some(names));
        let reference = load_nuscenes_reference(&root, &o).unwrap();
        assert_same_logs(&fast(&root, &o, 2), &reference, &format!("{names:?}"));
    }
}

// ---------------------------------------------------------------------------------------------
// Mutated tables.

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

/// A data root in a tempdir: `table` holds `bytes`, the other tables are links to the mini
/// ones.
fn root_with(table: &str, bytes: &[u8]) -> tempfile::TempDir {
    let src = dataroot().join("v1.0-mini");
    let dir = tempfile::tempdir().unwrap();
    let v = dir.path().join("v1.0-mini");
    std::fs::create_dir(&v).unwrap();
    for t in TABLES {
        if t == table {
            std::fs::write(v.join(t), bytes).unwrap();
        } else {
            std::os::unix::fs::symlink(src.join(t), v.join(t)).unwrap();
        }
    }
    dir
}

/// A random line index of `text` whose line contains `needle`.
fn line_with(rng: &mut StdRng, lines: &[&str], needle: &str) -> Option<usize> {
    let hits: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].contains(needle))
        .collect();
    (!hits.is_empty()).then(|| hits[rng.random_range(0..hits.len())])
}

/// One seeded change of a table's text; some keep it valid (the fast path must still take
/// it, or hand it over, and give the same), some break it.
fn mutate(rng: &mut StdRng, text: &str) -> (String, &'static str) {
    let mut lines: Vec<&str> = text.split('\n').collect();
    let owned: String;
    match rng.random_range(0..12) {
        0 => {
            // A digit of a number changed.
            let i = line_with(rng, &lines, ".").unwrap_or(0);
            let mut l = lines[i].to_string();
            if let Some(p) = l.rfind(|c: char| c.is_ascii_digit()) {
                let d = rng.random_range(0..10u8);
                l.replace_range(p..p + 1, &char::from(b'0' + d).to_string());
            }
            owned = l;
            lines[i] = &owned;
            (lines.join("\n"), "digit")
        }
        1 => {
            // A token replaced by another token of the table (a cross-reference elsewhere).
            let tokens: Vec<usize> = (0..lines.len())
                .filter(|&i| lines[i].contains("\": \"") && lines[i].len() > 40)
                .collect();
            let (a, b) = (
                tokens[rng.random_range(0..tokens.len())],
                tokens[rng.random_range(0..tokens.len())],
            );
            let key = lines[a].split(':').next().unwrap_or("").to_string();
            let value = lines[b].split(':').nth(1).unwrap_or("").to_string();
            owned = format!("{key}:{value}");
            lines[a] = &owned;
            (lines.join("\n"), "token")
        }
        2 => {
            let mut b = text.as_bytes().to_vec();
            let p = rng.random_range(0..b.len());
            b.remove(p);
            (String::from_utf8_lossy(&b).into_owned(), "delete byte")
        }
        3 => {
            let mut s = text.to_string();
            let p = rng.random_range(0..s.len());
            let c = [
                "{", "}", "[", "]", ",", ":", "\"", "\\", " ", "0", "e", "-", ".",
            ][rng.random_range(0..13)];
            if s.is_char_boundary(p) {
                s.insert_str(p, c);
            }
            (s, "insert char")
        }
        4 => {
            let (a, b) = (
                rng.random_range(0..lines.len()),
                rng.random_range(0..lines.len()),
            );
            lines.swap(a, b);
            (lines.join("\n"), "swap lines")
        }
        5 => (text.replace('\n', ""), "compact (valid)"),
        6 => (text.replace('\n', "\r\n  "), "CRLF and indent (valid)"),
        7 => {
            // Two fields of a row in the other order (valid).
            let i = line_with(rng, &lines, "\"token\":").unwrap_or(0);
            if i + 1 < lines.len() && lines[i + 1].contains("\": \"") {
                let a = lines[i].trim_end_matches(',').to_string() + ",";
                let b = lines[i + 1].trim_end_matches(',').to_string() + ",";
                owned = format!("{b}\n{a}");
                lines[i] = &owned;
                lines.remove(i + 1);
            }
            (lines.join("\n"), "reorder fields (valid)")
        }
        8 => {
            // An unknown field, with an escape the fast path does not take (valid).
            let i = line_with(rng, &lines, "\"token\":").unwrap_or(0);
            owned = format!(
                "\"extra\": {{\"a\": [1, -2.5e-3, null, \"x\\ny\"]}},\n{}",
                lines[i]
            );
            lines[i] = &owned;
            (lines.join("\n"), "unknown escaped field (valid)")
        }
        9 => {
            // A token in upper case everywhere (valid, not the fast path's form).
            let i = line_with(rng, &lines, "\"token\":").unwrap_or(0);
            let tok = lines[i].split('"').nth(3).unwrap_or("").to_string();
            if tok.len() == 32 {
                return (
                    text.replace(&tok, &tok.to_uppercase()),
                    "upper-case token (valid)",
                );
            }
            (text.to_string(), "unchanged")
        }
        10 => {
            let p = rng.random_range(0..text.len());
            let p = (0..=p)
                .rev()
                .find(|&q| text.is_char_boundary(q))
                .unwrap_or(0);
            (text[..p].to_string(), "truncate")
        }
        _ => {
            // A number made extreme or ill-typed.
            let i = line_with(rng, &lines, ".").unwrap_or(0);
            let lit = [
                "1e999",
                "-0",
                "1E5",
                "12345678901234567890123",
                "NaN",
                "0.1e-400",
                "\"3\"",
            ][rng.random_range(0..7)];
            let end = if lines[i].ends_with(',') { "," } else { "" };
            let key = lines[i]
                .find(':')
                .map(|p| lines[i][..=p].to_string() + " ")
                .unwrap_or_default();
            owned = format!("{key}{lit}{end}");
            lines[i] = &owned;
            (lines.join("\n"), "extreme number")
        }
    }
}

#[test]
fn mutated_tables_give_what_the_reference_gives() {
    let src = dataroot().join("v1.0-mini");
    let mut rng = StdRng::seed_from_u64(0x10ad_e5);
    let o = opts(false, None);
    let (mut loaded, mut declined) = (0, 0);
    let cases = 96;
    for case in 0..cases {
        // Mostly the three big tables the fast path streams.
        let table = [
            "sample_data.json",
            "ego_pose.json",
            "sample_annotation.json",
            "sample.json",
        ][case % 4];
        let text = std::fs::read_to_string(src.join(table)).unwrap();
        let (mutated, kind) = mutate(&mut rng, &text);
        let root = root_with(table, mutated.as_bytes());
        let what = format!("case {case}: {kind} in {table}");
        let reference = load_nuscenes_reference(root.path(), &o);
        match load_nuscenes_fast(root.path(), &o, 1 + case % 3).unwrap() {
            FastLoad::Loaded(logs) => {
                loaded += 1;
                let r = reference
                    .as_ref()
                    .unwrap_or_else(|e| panic!("{what}: fast path loaded, reference: {e:#}"));
                assert_same_logs(&logs, r, &what);
            }
            FastLoad::Declined(_) => declined += 1,
        }
        match (load_nuscenes(root.path(), &o), &reference) {
            (Ok(a), Ok(b)) => assert_same_logs(&a, b, &what),
            (Err(a), Err(b)) => assert_eq!(format!("{a:#}"), format!("{b:#}"), "{what}"),
            (a, b) => panic!(
                "{what}: load_nuscenes {:?} but the reference {:?}",
                a.is_ok(),
                b.is_ok()
            ),
        }
    }
    eprintln!("{cases} mutated cases: fast path loaded {loaded}, declined {declined}");
    // Both outcomes are exercised.
    assert!(
        loaded >= 10 && declined >= 10,
        "loaded {loaded}, declined {declined}"
    );
}

#[test]
fn valid_variants_the_fast_path_hands_over_load_the_same() {
    let src = dataroot().join("v1.0-mini");
    let o = opts(false, None);
    let reference = load_nuscenes_reference(&dataroot(), &o).unwrap();
    let ann = std::fs::read_to_string(src.join("sample_annotation.json")).unwrap();
    // An escape in an ignored field: valid JSON, outside the fast path's subset.
    let escaped = ann.replacen("\"prev\"", "\"x\": \"a\\u0041\", \"prev\"", 1);
    assert_ne!(escaped, ann);
    // Compact layout and other whitespace: inside it.
    let compact = ann.replace('\n', "").replace(": ", ":");
    for (text, fast_takes) in [(escaped, false), (compact, true)] {
        let root = root_with("sample_annotation.json", text.as_bytes());
        let got = load_nuscenes_fast(root.path(), &o, 2).unwrap();
        let why = match &got {
            FastLoad::Loaded(_) => "loaded".to_string(),
            FastLoad::Declined(why) => why.clone(),
        };
        assert_eq!(matches!(got, FastLoad::Loaded(_)), fast_takes, "{why}");
        assert_same_logs(
            &load_nuscenes(root.path(), &o).unwrap(),
            &reference,
            "variant",
        );
    }
}

#[test]
fn errors_are_the_references() {
    let src = dataroot().join("v1.0-mini");
    let o = opts(false, None);
    let sd = std::fs::read_to_string(src.join("sample_data.json")).unwrap();
    // A syntax error far into the table: the reference's message, with its line.
    let at = sd.len() * 3 / 4;
    let at = at + sd[at..].find("\"is_key_frame\": ").unwrap() + "\"is_key_frame\": ".len();
    let broken = format!("{}x{}", &sd[..at], &sd[at..]);
    let root = root_with("sample_data.json", broken.as_bytes());
    let e = format!("{:#}", load_nuscenes(root.path(), &o).unwrap_err());
    let line = broken[..at].matches('\n').count() + 1;
    assert!(
        e.contains("sample_data.json") && e.contains(&format!("line {line}")),
        "{e}"
    );
    assert_eq!(
        e,
        format!(
            "{:#}",
            load_nuscenes_reference(root.path(), &o).unwrap_err()
        )
    );
}

// ---------------------------------------------------------------------------------------------
// Trainval scale.

#[test]
fn synthetic_trainval_gives_the_committed_digest() {
    let Some(root) = std::env::var_os("SIM_EVAL_TRAINVAL_ROOT")
        .map(std::path::PathBuf::from)
        .filter(|p| p.join("v1.0-trainval").is_dir())
    else {
        eprintln!("skipped: SIM_EVAL_TRAINVAL_ROOT does not hold v1.0-trainval");
        return;
    };
    let o = LoadOptions {
        version: "v1.0-trainval".into(),
        scenes: None,
        load_maps: true,
    };
    let logs = fast(&root, &o, 2);
    assert_eq!(logs.len(), 850);
    assert_eq!(logs_digest(&logs), SYNTHETIC_TRAINVAL_DIGEST);
}
