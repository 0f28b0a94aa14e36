//! Seeded mutation fuzzing of the data parsers, bounded by a number of cases (never by time),
//! so it runs in CI in seconds and gives the same cases on every run.
//!
//! [`fuzz`] is generic: it takes a target `fn(&[u8]) -> anyhow::Result<()>` and a corpus folder
//! (every file in it is one valid input), runs each corpus file unmutated (it must give `Ok`),
//! then `cases` inputs made by stacking 1–3 random mutations on a corpus file: byte edits,
//! numbers replaced by extreme or ill-typed values, strings swapped with other strings of the
//! input (so cross-references point elsewhere), lines swapped, a byte-order mark. It asserts
//! that no case panics (`catch_unwind`) and that every `Err` names a file: the targets write
//! their input under a temporary folder whose name starts with [`FILE_MARK`], so every error
//! message must contain that path. A target also panics (so the case fails) when it gets `Ok`
//! with values that break the loader's promises (non-finite or out-of-range values, times that
//! do not increase). A failing input is written to the temp folder for replay.
//!
//! `SIM_EVAL_FUZZ_CASES` (per target) and `SIM_EVAL_FUZZ_SEED` override the defaults for a
//! longer local run; `SIM_EVAL_FUZZ_SHOW_ERRORS=1` prints every error. See docs/fuzzing.md.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use sim_eval::data::types::DrivingLog;
use sim_eval::data::{LoadOptions, load_nuscenes};
use sim_eval::eval::scenario;
use sim_eval::map::DrivableArea;

/// Prefix of the temporary folders the targets write their input to.
const FILE_MARK: &str = "sim-eval-fuzz-";
const DEFAULT_SEED: u64 = 0x5eed_da7a;
const TABLE_CASES: u64 = 1500;
const GEOJSON_CASES: u64 = 3000;
const SCENARIO_CASES: u64 = 3000;

// ---------------------------------------------------------------------------------------------
// The harness.

struct Config {
    name: &'static str,
    cases: u64,
    seed: u64,
    /// Every `Err` message (with its causes) must contain this.
    err_must_contain: &'static str,
}

#[derive(Debug, Default)]
struct Report {
    cases: u64,
    ok: u64,
    err: u64,
    panics: u64,
    /// `Err`s by kind (see [`error_kind`]).
    kinds: std::collections::BTreeMap<&'static str, u64>,
    /// Failures: what went wrong and where the input was saved.
    failures: Vec<String>,
}

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().map(|v| {
        v.parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a number"))
    })
}

fn corpus_files(corpus: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus)
        .unwrap_or_else(|e| panic!("corpus {}: {e}", corpus.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "empty corpus {}", corpus.display());
    files
        .into_iter()
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect()
}

/// Run `target` on the corpus and on `cfg.cases` mutants of it.
fn fuzz(target: fn(&[u8]) -> anyhow::Result<()>, corpus: &Path, cfg: &Config) -> Report {
    let inputs = corpus_files(corpus);
    let mut report = Report::default();
    for (path, bytes) in &inputs {
        if let Err(e) = target(bytes) {
            panic!("corpus file {} does not load: {e:#}", path.display());
        }
    }
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    for case in 0..cfg.cases {
        let (_, base) = &inputs[rng.random_range(0..inputs.len())];
        let mut data = base.clone();
        let n = rng.random_range(1..=3);
        for _ in 0..n {
            mutate(&mut data, base, &mut rng);
        }
        report.cases += 1;
        let outcome = catch_unwind(AssertUnwindSafe(|| target(&data)));
        let problem = match outcome {
            Ok(Ok(())) => {
                report.ok += 1;
                None
            }
            Ok(Err(e)) => {
                report.err += 1;
                let text = format!("{e:#}");
                *report.kinds.entry(error_kind(&text)).or_default() += 1;
                if std::env::var_os("SIM_EVAL_FUZZ_SHOW_ERRORS").is_some() {
                    println!("case {case}: {text}");
                }
                (!text.contains(cfg.err_must_contain))
                    .then(|| format!("error does not name a file: {text}"))
            }
            Err(p) => {
                report.panics += 1;
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                Some(format!("panic: {msg}"))
            }
        };
        if let Some(what) = problem {
            let saved =
                std::env::temp_dir().join(format!("sim-eval-fuzz-failure-{}-{case}", cfg.name));
            std::fs::write(&saved, &data).unwrap();
            report.failures.push(format!(
                "case {case} (seed {}): {what} [input saved to {}]",
                cfg.seed,
                saved.display()
            ));
        }
    }
    println!(
        "fuzz {}: {} cases (seed {:#x}): {} Ok, {} Err {:?}, {} panics, {} failures",
        cfg.name,
        report.cases,
        cfg.seed,
        report.ok,
        report.err,
        report.kinds,
        report.panics,
        report.failures.len()
    );
    report
}

/// A coarse kind of error message, for the summary line.
fn error_kind(text: &str) -> &'static str {
    const KINDS: [(&str, &[&str]); 3] = [
        ("missing file", &["missing nuScenes table file"]),
        (
            "range",
            &[
                "outside the physical range",
                "unit quaternion",
                "outside the accepted range",
                "invalid scenario",
            ],
        ),
        (
            "parse",
            &[
                "malformed JSON",
                "invalid row",
                "non-finite number",
                "byte-order mark",
                "did not contain valid UTF-8",
                "expected",
            ],
        ),
    ];
    KINDS
        .iter()
        .find(|(_, keys)| keys.iter().any(|k| text.contains(k)))
        .map_or("cross-check", |(kind, _)| kind)
}

/// Values that probe ranges, overflows and types.
const NUMBERS: &[&str] = &[
    "0",
    "-0",
    "-1",
    "0.5",
    "1e300",
    "-1e308",
    "1e999",
    "NaN",
    "-Infinity",
    "1e-320",
    "-9223372036854775807",
    "-9223372036854775808",
    "9223372036854775807",
    "9223372036854775808",
    "2305843009213693953",
    "49.999",
    "50",
    "1e7",
    "10000000.000001",
    "1.0011",
    "\"1\"",
    "null",
    "true",
    "[]",
    "{}",
    "[0, 0, 0, 0]",
];
const BYTES: &[u8] = b"\"{}[]:,0-e.\\\n \x00\xff";

/// One random mutation of `data`; `base` (the unmutated input) supplies strings to swap in.
fn mutate(data: &mut Vec<u8>, base: &[u8], rng: &mut StdRng) {
    if data.is_empty() {
        data.extend_from_slice(b"[]");
        return;
    }
    let len = data.len();
    let at = rng.random_range(0..len);
    match rng.random_range(0..17) {
        0 => data[at] ^= 1 << rng.random_range(0..8),
        1 => data[at] = BYTES[rng.random_range(0..BYTES.len())],
        2 => {
            let n = rng.random_range(1..=16).min(len - at);
            data.drain(at..at + n);
        }
        3 => {
            let n = rng.random_range(1..=64).min(len - at);
            let chunk = data[at..at + n].to_vec();
            let to = rng.random_range(0..=data.len());
            data.splice(to..to, chunk);
        }
        4 => data.truncate(at),
        5..=9 => {
            // Replace the number at or after `at`.
            if let Some((s, e)) = span_after(
                data,
                at,
                |b| b.is_ascii_digit() || b == b'-',
                |b| b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-'),
            ) {
                let lit = NUMBERS[rng.random_range(0..NUMBERS.len())].as_bytes();
                data.splice(s..e, lit.iter().copied());
            }
        }
        10..=14 => {
            // Replace the string at or after `at` with another string of the input (a token
            // swap: cross-references now point elsewhere), or with an empty one.
            if let Some((s, e)) = string_after(data, at) {
                let with = if rng.random_range(0..4) == 0 {
                    b"\"\"".to_vec()
                } else {
                    let from = rng.random_range(0..base.len());
                    string_after(base, from).map_or(b"\"\"".to_vec(), |(a, b)| base[a..b].to_vec())
                };
                data.splice(s..e, with);
            }
        }
        15 => {
            // Swap two lines (row order, or a table's header moving).
            let lines: Vec<usize> = std::iter::once(0)
                .chain(
                    data.iter()
                        .enumerate()
                        .filter(|(_, b)| **b == b'\n')
                        .map(|(i, _)| i + 1),
                )
                .filter(|&i| i < data.len())
                .collect();
            if lines.len() >= 2 {
                let (a, b) = (
                    rng.random_range(0..lines.len()),
                    rng.random_range(0..lines.len()),
                );
                let line = |i: usize| {
                    let s = lines[i];
                    let e = data[s..]
                        .iter()
                        .position(|&c| c == b'\n')
                        .map_or(data.len(), |p| s + p);
                    (s, e)
                };
                let ((s1, e1), (s2, e2)) = (line(a.min(b)), line(a.max(b)));
                if e1 <= s2 {
                    let (l1, l2) = (data[s1..e1].to_vec(), data[s2..e2].to_vec());
                    data.splice(s2..e2, l1);
                    data.splice(s1..e1, l2);
                }
            }
        }
        _ => {
            data.splice(0..0, *b"\xEF\xBB\xBF");
        }
    }
}

/// The span `[s, e)` of the first run that starts at or after `from` with a byte satisfying
/// `start` and continues while `cont` holds.
fn span_after(
    data: &[u8],
    from: usize,
    start: impl Fn(u8) -> bool,
    cont: impl Fn(u8) -> bool,
) -> Option<(usize, usize)> {
    let s = from + data[from..].iter().position(|&b| start(b))?;
    let e = s
        + 1
        + data[s + 1..]
            .iter()
            .position(|&b| !cont(b))
            .unwrap_or(data.len() - s - 1);
    Some((s, e))
}

/// The span of the first JSON string (with its quotes) that starts at or after `from`.
fn string_after(data: &[u8], from: usize) -> Option<(usize, usize)> {
    let s = from + data[from..].iter().position(|&b| b == b'"')?;
    let e = s + 1 + data[s + 1..].iter().position(|&b| b == b'"')?;
    Some((s, e + 1))
}

// ---------------------------------------------------------------------------------------------
// Targets.

/// The files a table bundle may write (anything else is dropped).
const BUNDLE_FILES: &[&str] = &[
    "v1.0-mini/scene.json",
    "v1.0-mini/log.json",
    "v1.0-mini/map.json",
    "v1.0-mini/sample.json",
    "v1.0-mini/sensor.json",
    "v1.0-mini/calibrated_sensor.json",
    "v1.0-mini/sample_data.json",
    "v1.0-mini/ego_pose.json",
    "v1.0-mini/category.json",
    "v1.0-mini/instance.json",
    "v1.0-mini/sample_annotation.json",
    "maps/drivable_area/test-city.geojson",
    "maps/drivable_area/flat-town.geojson",
];

/// Split a bundle: `=== <path>` lines start files, the lines up to the next header are its
/// bytes. Headers that are not in [`BUNDLE_FILES`] (e.g. mutated ones) drop their section.
fn bundle_files(data: &[u8]) -> Vec<(&'static str, Vec<u8>)> {
    let mut out: Vec<(&'static str, Vec<u8>)> = Vec::new();
    let mut current: Option<usize> = None;
    let mut dropping = false;
    for line in data.split_inclusive(|&b| b == b'\n') {
        if let Some(name) = line.strip_prefix(b"=== ") {
            let name = name.strip_suffix(b"\n").unwrap_or(name);
            match BUNDLE_FILES.iter().find(|f| f.as_bytes() == name) {
                Some(&f) => {
                    out.push((f, Vec::new()));
                    current = Some(out.len() - 1);
                    dropping = false;
                }
                None => dropping = true,
            }
            continue;
        }
        if let (Some(i), false) = (current, dropping) {
            out[i].1.extend_from_slice(line);
        }
    }
    out
}

fn temp_root() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(FILE_MARK)
        .tempdir()
        .expect("create a temp folder")
}

/// The nuScenes table loader (with maps) on a bundle of tables.
fn nuscenes_tables_target(data: &[u8]) -> anyhow::Result<()> {
    let root = temp_root();
    for (name, bytes) in bundle_files(data) {
        let p = root.path().join(name);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    let logs = load_nuscenes(root.path(), &LoadOptions::default())?;
    for l in &logs {
        check_log(l);
    }
    Ok(())
}

/// What an `Ok` log promises (a violation panics, which fails the case).
fn check_log(l: &DrivingLog) {
    let in_range = |v: f64| v.is_finite() && v.abs() <= 1e7;
    assert!(!l.ego.is_empty(), "{}: empty ego track", l.name);
    assert!(
        l.ego.windows(2).all(|w| w[0].t_us < w[1].t_us),
        "{}: ego times",
        l.name
    );
    for e in &l.ego {
        assert!(
            in_range(e.pose.x) && in_range(e.pose.y) && e.pose.yaw.is_finite(),
            "{e:?}"
        );
        assert!(
            e.speed.is_finite() && e.accel.is_finite() && e.yaw_rate.is_finite(),
            "{e:?}"
        );
    }
    assert!(
        l.keyframes.windows(2).all(|w| w[0] < w[1]),
        "{}: keyframes",
        l.name
    );
    assert!(
        l.keyframes.iter().all(|&k| k < l.ego.len()),
        "{}: keyframes",
        l.name
    );
    for a in &l.agents {
        assert!(!a.poses.is_empty(), "{}: {} has no pose", l.name, a.id);
        assert!(
            a.poses.windows(2).all(|w| w[0].t_us < w[1].t_us),
            "{}: {} times",
            l.name,
            a.id
        );
        assert!(
            a.size.iter().all(|&s| s > 0.0 && s < 50.0),
            "{}: {} size {:?}",
            l.name,
            a.id,
            a.size
        );
        for p in &a.poses {
            assert!(
                in_range(p.pose.x) && in_range(p.pose.y) && p.pose.yaw.is_finite(),
                "{p:?}"
            );
        }
    }
    if let Some(m) = &l.map {
        std::hint::black_box(m.contains(l.ego[0].pose.xy()));
    }
}

/// The GeoJSON drivable-area parser and index on one file.
fn geojson_target(data: &[u8]) -> anyhow::Result<()> {
    let root = temp_root();
    let p = root.path().join("area.geojson");
    std::fs::write(&p, data).unwrap();
    let area = DrivableArea::load(&p)?;
    let (lo, hi) = area.bounds();
    assert!(
        lo.iter()
            .chain(&hi)
            .all(|v| v.is_finite() && v.abs() <= 1e7),
        "{lo:?} {hi:?}"
    );
    for p in [
        lo,
        hi,
        [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])],
        [1e6, -1e6],
    ] {
        std::hint::black_box((area.contains(p), area.outside_by(p)));
    }
    Ok(())
}

/// The scenario parser on one file: `scenario::load` reads it (UTF-8, an optional BOM) and
/// calls `scenario::parse`, which the text is also given to directly.
fn scenario_target(data: &[u8]) -> anyhow::Result<()> {
    let root = temp_root();
    let p = root.path().join("s.toml");
    std::fs::write(&p, data).unwrap();
    let loaded = scenario::load(p.to_str().unwrap())?;
    let s = &loaded.scenario;
    let direct = scenario::parse(std::str::from_utf8(data).unwrap(), &p).unwrap();
    assert_eq!(&direct, s, "load and parse disagree");
    check_scenario(s);
    Ok(())
}

/// What an `Ok` scenario promises (a violation panics, which fails the case).
fn check_scenario(s: &scenario::Scenario) {
    assert!(
        s.horizon_s > 0.0 && s.horizon_s <= 60.0,
        "horizon_s {}",
        s.horizon_s
    );
    let every = s.source.start_every_s;
    assert!(
        every > 0.0 && ((every / 0.5) - (every / 0.5).round()).abs() <= 1e-9,
        "start_every_s {every}"
    );
    assert!(s.source.scenes.as_ref().is_none_or(|v| !v.is_empty()));
    assert_ne!(s.source.max_starts_per_scene, Some(0));
    let q = &s.perturbation;
    for v in [
        q.lateral_m,
        q.heading_deg,
        q.speed_scale,
        q.accel_noise_std,
        q.steer_noise_std,
    ] {
        assert!(v.is_finite(), "{q:?}");
    }
    assert!(q.lateral_m.abs() <= 20.0 && q.speed_scale >= 0.0, "{q:?}");
    assert!(
        q.accel_noise_std >= 0.0 && q.steer_noise_std >= 0.0,
        "{q:?}"
    );
    s.controller.validate().unwrap();
    let t = &s.thresholds;
    assert!(t.drift_rel >= 0.0 && t.drift_rel.is_finite(), "{t:?}");
    assert!(t.rate_abs >= 0.0 && t.rate_abs.is_finite(), "{t:?}");
    let p = &s.planner;
    assert_eq!(
        p.checkpoint.is_some() as u8 + p.train.is_some() as u8 + p.expert as u8,
        1
    );
    if let Some(spec) = &p.train {
        spec.validate().unwrap();
    }
    if let Some(h) = &s.highway {
        h.validate().unwrap();
    }
}

fn corpus(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fuzz-corpus")
        .join(name)
}

fn run(name: &'static str, target: fn(&[u8]) -> anyhow::Result<()>, default_cases: u64) {
    let cfg = Config {
        name,
        cases: env_u64("SIM_EVAL_FUZZ_CASES").unwrap_or(default_cases),
        seed: env_u64("SIM_EVAL_FUZZ_SEED").unwrap_or(DEFAULT_SEED),
        err_must_contain: FILE_MARK,
    };
    let r = fuzz(target, &corpus(name), &cfg);
    assert_eq!(r.cases, cfg.cases);
    assert!(
        r.failures.is_empty(),
        "{} of {} cases failed:\n{}",
        r.failures.len(),
        r.cases,
        r.failures
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
    // The mutants must reach the loader's checks, not only the JSON parser.
    assert!(r.ok > 0 && r.err > 0, "{r:?}");
}

#[test]
fn fuzz_nuscenes_tables() {
    run("nuscenes-tables", nuscenes_tables_target, TABLE_CASES);
}

#[test]
fn fuzz_geojson() {
    run("geojson", geojson_target, GEOJSON_CASES);
}

#[test]
fn fuzz_scenarios() {
    run("scenarios", scenario_target, SCENARIO_CASES);
}

#[test]
fn the_harness_catches_panics_and_unnamed_errors() {
    fn panics(data: &[u8]) -> anyhow::Result<()> {
        assert!(data.len() < 1_000_000 && !data.contains(&b'q'), "boom");
        anyhow::bail!("no file named here")
    }
    let cfg = Config {
        name: "selftest",
        cases: 50,
        seed: 1,
        err_must_contain: FILE_MARK,
    };
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a"), b"[]").unwrap();
    // The corpus must load.
    let r = catch_unwind(AssertUnwindSafe(|| fuzz(panics, dir.path(), &cfg)));
    assert!(r.is_err(), "a corpus file that fails is reported");
    fn named(data: &[u8]) -> anyhow::Result<()> {
        if data == b"[]" {
            return Ok(());
        }
        assert!(data.len() % 2 == 0, "boom");
        anyhow::bail!("nothing named")
    }
    let r = fuzz(named, dir.path(), &cfg);
    assert_eq!(r.cases, 50);
    assert_eq!(r.failures.len() as u64, r.err + r.panics);
    assert!(r.err > 0 && r.panics > 0, "{r:?}");
}
