//! Fault injection: checkpoint writes interrupted at each file (an error and a kill),
//! concurrent writers into one checkpoint folder, swapped planner-cache entries, a full
//! disk, and a planner that returns NaN. Each test asserts the error text and that what is
//! left on disk is complete and self-consistent (the manifest verifies, the config matches
//! the weights). Runs the release binary on the nuScenes mini data (`NUSCENES_DATAROOT`).
//!
//! The interruption uses the writer's test hook `SIM_EVAL_FAULT_DIR_WRITE`
//! (`fail-after:N`, `abort-after:N`; see `sim_eval::util::io::FAULT_ENV` and
//! docs/fuzzing.md). The disk-full test mounts a small tmpfs, which needs root; where the
//! mount fails it prints the reason and returns.

mod common;
use common::{ctx, dataroot};

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use sim_eval::data::types::DrivingLog;
use sim_eval::data::{LoadOptions, load_nuscenes, split_scenes};
use sim_eval::eval::planners::{cached_planner, training_key};
use sim_eval::learn::checkpoint::{
    CONFIG_FILE, METRICS_FILE, TRAINING_KEY_FILE, WEIGHTS_FILE, load_planner, read_verified,
};
use sim_eval::learn::train::TrainSpec;
use sim_eval::observation::{Frame, Observation};
use sim_eval::planner::encoding::Encoding;
use sim_eval::planner::{Plan, Planner};
use sim_eval::util::io::FAULT_ENV;

fn sim_eval() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sim-eval"));
    c.env("NUSCENES_DATAROOT", dataroot()).env_remove(FAULT_ENV);
    c
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `train` with one epoch of a small network (fast), seed `seed`, widths `hidden`.
fn train_cmd(out: &Path, seed: u64, hidden: &str) -> Command {
    let mut c = sim_eval();
    c.args(["train", "--epochs", "1", "--hidden", hidden, "--seed"])
        .arg(seed.to_string())
        .arg("--out")
        .arg(out);
    c
}

/// Every file of a folder, by name.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().into_string().unwrap(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    v.sort();
    v
}

/// The checkpoint verifies, its config matches its weights, and config and metrics belong
/// to the same run; returns its seed.
fn assert_consistent(dir: &Path) -> u64 {
    let (cfg, planner) = load_planner(dir).unwrap_or_else(|e| panic!("{e:#}"));
    let files = read_verified(dir).unwrap();
    let metrics: serde_json::Value =
        serde_json::from_slice(files.get(METRICS_FILE).expect("metrics listed")).unwrap();
    assert_eq!(metrics["seed"], cfg.train.seed, "metrics of another run");
    assert_eq!(metrics["encoding"], cfg.train.encoding.to_string());
    assert_eq!(planner.mlp.layers.len(), cfg.model.hidden.len() + 1);
    for (l, w) in planner.mlp.layers.iter().zip(&cfg.model.hidden) {
        assert_eq!(l.n_out, *w);
    }
    cfg.train.seed
}

#[test]
fn a_checkpoint_write_interrupted_at_each_file_leaves_the_old_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let ck = d.path().join("ck");
    let o = train_cmd(&ck, 1, "8").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        names(&ck),
        [
            "config.json",
            "manifest.json",
            "metrics.json",
            "model.safetensors"
        ]
    );
    let old = snapshot(&ck);
    assert_eq!(assert_consistent(&ck), 1);
    // The folder has 4 files (weights, config, metrics, manifest): fail before each, and
    // after the last one (before the swap).
    for n in 0..=4 {
        let o = train_cmd(&ck, 2, "12")
            .env(FAULT_ENV, format!("fail-after:{n}"))
            .output()
            .unwrap();
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(
            e.contains(&format!("cannot write {}", ck.display()))
                && e.contains(&format!("fault injected by {FAULT_ENV} after {n} file(s)")),
            "{e}"
        );
        assert!(!e.contains("panicked"), "{e}");
        assert_eq!(snapshot(&ck), old, "fail-after:{n} changed the checkpoint");
        assert_eq!(
            names(d.path()),
            ["ck"],
            "fail-after:{n} left a temporary folder"
        );
    }
    // A kill in the middle (abort) leaves the old checkpoint and a temporary folder, which
    // the next write removes; a dead writer's temporary file of an older build inside the
    // folder goes with it, a live process's file beside it stays.
    for n in [1, 3] {
        let o = train_cmd(&ck, 2, "12")
            .env(FAULT_ENV, format!("abort-after:{n}"))
            .output()
            .unwrap();
        assert!(!o.status.success() && o.status.code().is_none(), "{o:?}");
        assert_eq!(snapshot(&ck), old, "abort-after:{n} changed the checkpoint");
    }
    // The second aborted run removed the first one's folder when it started; its own is
    // left.
    let left = names(d.path());
    assert_eq!(left.len(), 2, "one aborted temporary folder: {left:?}");
    assert!(left[0].starts_with(".ck.") && left[1] == "ck", "{left:?}");
    std::fs::write(ck.join(".metrics.json.4294967295.tmp"), b"{").unwrap();
    let live = d.path().join(format!(".ck.{}.tmp", std::process::id()));
    std::fs::write(&live, b"a live writer's").unwrap();
    let o = train_cmd(&ck, 3, "12").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(assert_consistent(&ck), 3);
    assert_eq!(
        names(&ck),
        [
            "config.json",
            "manifest.json",
            "metrics.json",
            "model.safetensors"
        ]
    );
    let mut want = vec![
        live.file_name().unwrap().to_str().unwrap().to_string(),
        "ck".into(),
    ];
    want.sort();
    assert_eq!(
        names(d.path()),
        want,
        "the dead writers' folders are removed"
    );
}

#[test]
fn concurrent_train_into_one_folder_ends_with_one_complete_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let ck = d.path().join("ck");
    let rounds = 20;
    let mut winners = [0usize; 2];
    for r in 0..rounds {
        // Two writers with other seeds and other widths: a mix of their files would fail
        // the manifest, the shape check or the seed comparison.
        let seeds = [100 + 2 * r, 101 + 2 * r];
        let spawn = |seed, hidden| {
            train_cmd(&ck, seed, hidden)
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        };
        let (a, b) = (spawn(seeds[0], "8"), spawn(seeds[1], "12"));
        let (oa, ob) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
        for o in [&oa, &ob] {
            assert!(o.status.success(), "round {r}: {}", stderr(o));
        }
        let seed = assert_consistent(&ck);
        let k = seeds
            .iter()
            .position(|&s| s == seed)
            .unwrap_or_else(|| panic!("round {r}: seed {seed} is neither writer's"));
        winners[k] += 1;
        assert_eq!(
            names(&ck),
            [
                "config.json",
                "manifest.json",
                "metrics.json",
                "model.safetensors"
            ],
            "round {r}"
        );
        assert_eq!(names(d.path()), ["ck"], "round {r}: temporary folders left");
    }
    println!(
        "concurrent train --out, {rounds} rounds: the last swap was writer A's {} times, B's {} times; every round complete",
        winners[0], winners[1]
    );
}

fn mini_logs(scenes: &[&str]) -> Vec<DrivingLog> {
    load_nuscenes(
        &dataroot(),
        &LoadOptions {
            version: "v1.0-mini".into(),
            scenes: Some(scenes.iter().map(|s| s.to_string()).collect()),
            load_maps: false,
        },
    )
    .unwrap()
}

fn swap_dirs(a: &Path, b: &Path) {
    let t = a.with_extension("swap");
    std::fs::rename(a, &t).unwrap();
    std::fs::rename(b, a).unwrap();
    std::fs::rename(&t, b).unwrap();
}

#[test]
fn swapped_cache_entries_are_retrained_not_used() {
    let cache = tempfile::tempdir().unwrap();
    let ctx = ctx(cache.path());
    let scenes = split_scenes("v1.0-mini", "mini_train").unwrap();
    let logs = mini_logs(&[&scenes[0], &scenes[1]]);
    let spec = |encoding| TrainSpec {
        encoding,
        epochs: 2,
        hidden: vec![8],
        ..TrainSpec::default()
    };
    let (sa, sb) = (spec(Encoding::Relative), spec(Encoding::ResidualChain));
    let entry =
        |s: &TrainSpec, l: &[DrivingLog]| cache.path().join(&training_key(s, "v1.0-mini", l)[..16]);
    let pa = cached_planner(&ctx, &sa, "v1.0-mini", &logs).unwrap();
    let pb = cached_planner(&ctx, &sb, "v1.0-mini", &logs).unwrap();
    assert_ne!(pa.mlp, pb.mlp);
    let (da, db) = (entry(&sa, &logs), entry(&sb, &logs));
    let key_of = |d: &Path| std::fs::read_to_string(d.join(TRAINING_KEY_FILE)).unwrap();
    assert_eq!(key_of(&da).trim(), training_key(&sa, "v1.0-mini", &logs));

    // Swap the two entries: each is now in the other's place, complete and verifiable.
    swap_dirs(&da, &db);
    assert_eq!(load_planner(&da).unwrap().1.mlp, pb.mlp);
    let again = cached_planner(&ctx, &sa, "v1.0-mini", &logs).unwrap();
    assert_eq!(
        again.mlp, pa.mlp,
        "used the swapped-in residual-chain entry"
    );
    assert_eq!(key_of(&da).trim(), training_key(&sa, "v1.0-mini", &logs));
    assert_eq!(
        load_planner(&da).unwrap().1.mlp,
        pa.mlp,
        "entry not replaced"
    );
    let again = cached_planner(&ctx, &sb, "v1.0-mini", &logs).unwrap();
    assert_eq!(again.mlp, pb.mlp);

    // Swap only the weights: the manifest catches it.
    let (wa, wb) = (da.join(WEIGHTS_FILE), db.join(WEIGHTS_FILE));
    swap_dirs(&wa, &wb);
    assert!(format!("{:#}", load_planner(&da).unwrap_err()).contains("does not match"));
    assert_eq!(
        cached_planner(&ctx, &sa, "v1.0-mini", &logs).unwrap().mlp,
        pa.mlp
    );

    // Same spec and scene names, other data (a pose moved): only the data fingerprint in
    // the key tells them apart. Put the entry trained on the original logs in the place of
    // the moved logs' entry.
    let mut moved = logs.clone();
    moved[0].ego[5].pose.x += 1.0;
    let dm = entry(&sa, &moved);
    assert_ne!(dm, da);
    let pm = cached_planner(&ctx, &sa, "v1.0-mini", &moved).unwrap();
    assert_ne!(pm.mlp, pa.mlp, "the moved pose changes the training");
    std::fs::remove_dir_all(&dm).unwrap();
    let copy = |from: &Path, to: &Path| {
        std::fs::create_dir(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    };
    copy(&da, &dm);
    let cfg = load_planner(&dm).unwrap().0;
    assert_eq!(cfg.train, sa, "the spec alone would accept it");
    assert_eq!(
        cfg.data.train_scenes,
        [scenes[0].clone(), scenes[1].clone()]
    );
    let again = cached_planner(&ctx, &sa, "v1.0-mini", &moved).unwrap();
    assert_eq!(again.mlp, pm.mlp, "used the entry of other data");
    assert_eq!(key_of(&dm).trim(), training_key(&sa, "v1.0-mini", &moved));

    // An entry from an older build (no training key) is retrained too.
    std::fs::remove_file(da.join(TRAINING_KEY_FILE)).unwrap();
    sim_eval::learn::checkpoint::reseal(&da).unwrap();
    assert_eq!(
        cached_planner(&ctx, &sa, "v1.0-mini", &logs).unwrap().mlp,
        pa.mlp
    );
    assert!(da.join(TRAINING_KEY_FILE).is_file());
}

/// A small tmpfs, unmounted on drop.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(size: &str) -> Option<Tmpfs> {
        let dir = tempfile::tempdir().unwrap();
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .output();
        match o {
            Ok(o) if o.status.success() => Some(Tmpfs { dir }),
            Ok(o) => {
                println!(
                    "skipped: cannot mount a tmpfs ({}): {}",
                    o.status,
                    stderr(&o).trim()
                );
                None
            }
            Err(e) => {
                println!("skipped: cannot run mount: {e}");
                None
            }
        }
    }
    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

fn scenario_file(dir: &Path, name: &str, body: &str) -> PathBuf {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, body).unwrap();
    p
}

const SMALL_EXPERT: &str = "description = \"x\"\nhorizon_s = 2.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 1\n[planner]\nexpert = true\n";

#[test]
fn a_full_disk_is_an_error_naming_the_path() {
    let Some(fs) = Tmpfs::mount("64k") else {
        return;
    };
    // A plain write.
    let target = fs.path().join("big.json");
    let e = sim_eval::util::io::write_atomic(&target, &vec![b'x'; 1 << 20]).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains(&format!("cannot write {}", target.display())) && e.contains("No space left"),
        "{e}"
    );
    assert!(
        names(fs.path()).is_empty(),
        "partial output: {:?}",
        names(fs.path())
    );

    // A checkpoint (weights of 256×256 do not fit in 64 KB).
    let ck = fs.path().join("ck");
    let o = train_cmd(&ck, 1, "256,256").output().unwrap();
    let e = stderr(&o);
    println!("a checkpoint onto a full disk: {e}");
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains(&format!("cannot write {}", ck.display())) && e.contains("No space left"),
        "{e}"
    );
    assert!(!e.contains("panicked"), "{e}");
    assert!(
        names(fs.path()).is_empty(),
        "partial output: {:?}",
        names(fs.path())
    );

    // The reports of a run (the plot is written first).
    let work = tempfile::tempdir().unwrap();
    let sc = scenario_file(work.path(), "tiny", SMALL_EXPERT);
    let reports = fs.path().join("reports");
    std::fs::create_dir(&reports).unwrap();
    std::fs::write(fs.path().join("filler"), vec![0u8; 60 * 1024]).ok();
    let o = sim_eval()
        .arg("run")
        .arg(&sc)
        .arg("--reports")
        .arg(&reports)
        .output()
        .unwrap();
    let e = stderr(&o);
    println!("reports onto a full disk: {e}");
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains(&reports.join("tiny.").display().to_string()),
        "{e}"
    );
    assert!(!e.contains("panicked"), "{e}");
    assert!(
        names(&reports).is_empty(),
        "partial output: {:?}",
        names(&reports)
    );

    // A recording, with the disk full from the start and filling up midway (rerun's own
    // flush used to wait for ever in some of these; its message named no file).
    let rrd = fs.path().join("run.rrd");
    for fill_kb in [60, 56, 32, 16, 0] {
        std::fs::remove_file(fs.path().join("filler")).ok();
        if fill_kb > 0 {
            std::fs::write(fs.path().join("filler"), vec![0u8; fill_kb * 1024]).ok();
        }
        let o = sim_eval()
            .arg("run")
            .arg(&sc)
            .arg("--reports")
            .arg(work.path().join("reports"))
            .arg("--rrd")
            .arg(&rrd)
            .output()
            .unwrap();
        let e = stderr(&o);
        println!("recording onto a disk with {fill_kb} KB of 64 KB taken: {e}");
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(
            e.contains(&format!("cannot record to {}", rrd.display()))
                && e.contains(&format!(
                    "could not finish {}/.run.rrd.",
                    fs.path().display()
                ))
                && e.contains("is the disk full"),
            "{e}"
        );
        assert!(!e.contains("panicked"), "{e}");
        assert!(!rrd.exists());
        assert!(
            names(fs.path())
                .iter()
                .all(|n| n == "reports" || n == "filler"),
            "partial output: {:?}",
            names(fs.path())
        );
    }
}

/// Returns NaN waypoints.
struct NanPlanner;

impl Planner for NanPlanner {
    fn name(&self) -> String {
        "nan-planner".into()
    }
    fn frame(&self) -> Frame {
        Frame::Ego
    }
    fn plan(&self, _: &Observation) -> Plan {
        let mut p = [[1.0, 0.0]; 6];
        p[3][1] = f64::NAN;
        p
    }
}

#[test]
fn a_non_finite_plan_is_an_error_naming_scene_time_and_planner() {
    use sim_eval::sim::dynamics::DynamicsKind;
    use sim_eval::sim::log_replay::{LoopConfig, drive_log, episode_starts};
    let scenes = split_scenes("v1.0-mini", "mini_val").unwrap();
    let logs = mini_logs(&[&scenes[0]]);
    let log = &logs[0];
    let scene = sim_eval::observation::scene::LogScene::new(log);
    let starts = episode_starts(log, 4.0, 0.5, Some(2));
    assert_eq!(starts.len(), 2);
    for (k, &t0) in starts.iter().enumerate() {
        let mut cfg = LoopConfig::unperturbed(4.0, DynamicsKind::Kinematic);
        cfg.open_loop = k == 1;
        let e = match drive_log(&scene, t0, &NanPlanner, &cfg) {
            Ok(_) => panic!("a NaN plan was driven"),
            Err(e) => format!("{e:#}"),
        };
        assert!(
            e.contains(&log.name)
                && e.contains("planner nan-planner returned a non-finite plan at t = 0.0 s")
                && e.contains(&format!("({t0} µs)")),
            "{e}"
        );
    }
}

#[test]
fn a_nan_checkpoint_fails_eval_and_run_naming_it() {
    let d = tempfile::tempdir().unwrap();
    let ck = d.path().join("ck");
    let o = train_cmd(&ck, 1, "8").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    // Every float of the weights NaN, then a manifest over the edit (so that only the
    // finiteness check stands in the way).
    let bytes = std::fs::read(ck.join(WEIGHTS_FILE)).unwrap();
    let h = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut nan = bytes[..8 + h].to_vec();
    for _ in (8 + h..bytes.len()).step_by(4) {
        nan.extend_from_slice(&f32::NAN.to_le_bytes());
    }
    std::fs::write(ck.join(WEIGHTS_FILE), nan).unwrap();
    sim_eval::learn::checkpoint::reseal(&ck).unwrap();
    let weights = ck.join(WEIGHTS_FILE).display().to_string();
    let o = sim_eval()
        .args(["eval", "--checkpoint"])
        .arg(&ck)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains(&weights) && e.contains("holds a non-finite weight (NaN at index 0)"),
        "{e}"
    );
    assert!(
        o.stdout.is_empty(),
        "printed numbers: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    let sc = scenario_file(
        d.path(),
        "nan",
        &format!(
            "description = \"x\"\nhorizon_s = 2.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 1\n[planner]\ncheckpoint = \"{}\"\n",
            ck.display()
        ),
    );
    let o = sim_eval()
        .arg("run")
        .arg(&sc)
        .arg("--reports")
        .arg(d.path().join("reports"))
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains(&weights) && e.contains("non-finite"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(!d.path().join("reports").exists(), "partial output");
    // The config edited under the same weights file: the manifest refuses it.
    let cfg = ck.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\"seed\": 1", "\"seed\": 2");
    std::fs::write(&cfg, text).unwrap();
    let o = sim_eval()
        .args(["eval", "--checkpoint"])
        .arg(&ck)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains(&cfg.display().to_string())
            && e.contains("does not match")
            && e.contains("manifest.json"),
        "{e}"
    );
}
