//! End-to-end tests of the `sim-eval` binary on the real nuScenes mini data (data root from
//! NUSCENES_DATAROOT): outputs, determinism, and clear errors with a non-zero exit.

mod common;
use common::dataroot;

use std::path::Path;
use std::process::{Command, Output};

fn sim_eval(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sim-eval"))
        .args(args)
        .env("NUSCENES_DATAROOT", dataroot())
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn train(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--encoding",
        "residual-chain",
        "--loss",
        "l2",
        "--epochs",
        "15",
        "--seed",
        "4",
        "--hidden",
        "64,64",
    ];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    sim_eval(&args)
}

#[test]
fn train_writes_checkpoint_and_same_seed_gives_identical_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let o = train(&a, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("constant-velocity")
            && table.contains("linear-regression")
            && table.contains("val"),
        "{table}"
    );
    assert!(train(&b, &[]).status.success());
    for f in [
        "model.safetensors",
        "config.json",
        "metrics.json",
        "manifest.json",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    let ma = std::fs::read(a.join("metrics.json")).unwrap();
    assert_eq!(
        ma,
        std::fs::read(b.join("metrics.json")).unwrap(),
        "same seed, different metrics.json"
    );
    let m: serde_json::Value = serde_json::from_slice(&ma).unwrap();
    assert_eq!(m["attribution"], "nuScenes, Motional, CC BY-NC-SA 4.0");
    assert_eq!(m["model"]["val"]["windows"], 60);
    // A different seed gives different numbers (the test can fail).
    let c = dir.path().join("c");
    assert!(
        sim_eval(&[
            "train",
            "--encoding",
            "residual-chain",
            "--loss",
            "l2",
            "--epochs",
            "15",
            "--seed",
            "5",
            "--hidden",
            "64,64",
            "--out",
            c.to_str().unwrap()
        ])
        .status
        .success()
    );
    assert_ne!(ma, std::fs::read(c.join("metrics.json")).unwrap());
    // eval reproduces the model's val metrics from the checkpoint.
    let e = sim_eval(&["eval", "--checkpoint", a.to_str().unwrap()]);
    assert!(e.status.success(), "{}", stderr(&e));
    let model_val = table
        .lines()
        .find(|l| l.starts_with("residual-chain") && l.contains(" val "))
        .unwrap()
        .to_string();
    assert!(
        String::from_utf8_lossy(&e.stdout).contains(&model_val),
        "eval differs:\n{}\nvs\n{model_val}",
        String::from_utf8_lossy(&e.stdout)
    );
}

#[test]
fn training_options_are_honoured() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("es");
    let o = train(
        &out,
        &[
            "--early-stopping",
            "3",
            "--frame",
            "translate",
            "--agents",
            "vehicles",
            "--stride",
            "0.5s",
            "--augment",
            "none",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["train"]["frame"], "translate");
    assert_eq!(cfg["train"]["agents_vehicles"], true);
    assert_eq!(cfg["train"]["augment_mirror"], false);
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    // Early stopping records the held-out loss every epoch.
    assert!(
        m["history"][0]["holdout_loss"].is_number(),
        "{}",
        m["history"][0]
    );
}

#[test]
fn corrupt_checkpoint_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    assert!(train(&ck, &[]).status.success());
    let bytes = std::fs::read(ck.join("model.safetensors")).unwrap();
    std::fs::write(ck.join("model.safetensors"), &bytes[..bytes.len() / 3]).unwrap();
    let o = sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("model.safetensors") && e.contains("corrupt"),
        "{e}"
    );
    assert!(!e.contains("panicked"), "{e}");
    // A config edited by hand no longer matches the manifest; the error names the file.
    std::fs::write(ck.join("config.json"), b"{ \"format\": ").unwrap();
    let e = stderr(&sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]));
    assert!(
        e.contains("ck/config.json: corrupt checkpoint") && e.contains("manifest.json"),
        "{e}"
    );
    // With a manifest over it (a deliberate edit), the parse error gives line and column.
    sim_eval::learn::checkpoint::reseal(&ck).unwrap();
    let e = stderr(&sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]));
    assert!(e.contains("config.json") && e.contains("line 1"), "{e}");
}

/// Exit status 1 (2 for `check`), one `error:` line naming the file, field or value, no panic.
fn assert_fails(o: &Output, code: i32, wants: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(code), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert_eq!(
        e.lines().filter(|l| l.starts_with("error:")).count(),
        1,
        "{e}"
    );
    for w in wants {
        assert!(e.contains(w), "{w:?} not in: {e}");
    }
}

/// `train` with one epoch (and `--hidden 16,16` unless `extra` gives widths).
fn small_train(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["train", "--epochs", "1"];
    if !extra.contains(&"--hidden") {
        args.extend_from_slice(&["--hidden", "16,16"]);
    }
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    sim_eval(&args)
}

#[test]
fn settings_out_of_range_fail_with_the_field_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ck");
    let o = small_train(&out, &["--hidden", "0,0"]);
    assert_fails(
        &o,
        1,
        &["hidden widths must each be 1 to 4096, got 0 in [0, 0]"],
    );
    // Was an abort on a 64 GB allocation.
    let o = small_train(&out, &["--hidden", "1000000000,1000000000"]);
    assert_fails(
        &o,
        1,
        &["hidden widths must each be 1 to 4096, got 1000000000"],
    );
    // Was clamped to 7 while the report said 8 scenes.
    let o = small_train(&out, &["--early-stopping", "3", "--holdout-scenes", "100"]);
    assert_fails(
        &o,
        1,
        &[
            "holdout_scenes = 100 leaves no train scene to fit: 8 were given, so at most 7 can be held out",
        ],
    );
    assert!(!out.exists(), "no partial output");
    let venv_file = dir.path().join("venv");
    std::fs::write(&venv_file, b"").unwrap();
    let o = sim_eval(&[
        "train",
        "--source",
        "highway-env",
        "--python-env",
        venv_file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_fails(
        &o,
        1,
        &[venv_file.to_str().unwrap(), "is a file, not a venv folder"],
    );

    let scenario = |name: &str, body: &str| {
        let p = dir.path().join(format!("{name}.toml"));
        std::fs::write(&p, body).unwrap();
        p.to_str().unwrap().to_string()
    };
    let base = "description = \"x\"\nhorizon_s = 2.0\n[source]\nsplit = \"mini_val\"\nmax_starts_per_scene = 1\n[planner]\nexpert = true\n";
    let reports = dir.path().join("reports");
    let run = |path: &str| sim_eval(&["run", path, "--reports", reports.to_str().unwrap()]);
    for (name, body, want) in [
        // Was a hang.
        (
            "long",
            base.replace("horizon_s = 2.0", "horizon_s = 1e13"),
            "horizon_s must be in (0, 60] seconds, got 10000000000000",
        ),
        (
            "gain",
            format!("{base}[controller]\nspeed_kp = -3.0\n"),
            "controller.speed_kp must be positive and finite, got -3",
        ),
        (
            "offset",
            format!("{base}[perturbation]\nlateral_m = 50.0\n"),
            "perturbation.lateral_m must be within ±20 m, got 50",
        ),
        // Was reported as a history problem.
        (
            "starts",
            base.replace("max_starts_per_scene = 1", "max_starts_per_scene = 0"),
            "source.max_starts_per_scene = 0 drives no episode",
        ),
        // Printed an empty scene list.
        (
            "scenes",
            base.replace("split = \"mini_val\"", "scenes = []"),
            "source.scenes is empty",
        ),
    ] {
        let p = scenario(name, &body);
        assert_fails(&run(&p), 1, &[&p, want]);
        // `check` keeps exit status 2 for a check that cannot run.
        let o = sim_eval(&["check", &p, "--baselines", dir.path().to_str().unwrap()]);
        assert_fails(&o, 2, &[&p, want]);
    }
    assert!(!reports.exists(), "no partial output");
    // A directory is not "missing".
    let o = run(dir.path().to_str().unwrap());
    assert_fails(&o, 1, &["is a directory, not a scenario file"]);
    // A byte-order mark is accepted.
    let p = scenario("bom", &format!("\u{feff}{base}"));
    let o = run(&p);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_checkpoint_whose_config_does_not_match_its_weights_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    assert!(small_train(&ck, &[]).status.success());
    // "hidden": [256] over 2-layer weights used to give exit 0 and an ADE.
    let cfg = ck.join("config.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&cfg).unwrap()).unwrap();
    v["model"]["hidden"] = serde_json::json!([256]);
    v["train"]["hidden"] = serde_json::json!([256]);
    std::fs::write(&cfg, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    let o = sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]);
    assert_fails(&o, 1, &["ck/config.json: corrupt checkpoint"]);
    sim_eval::learn::checkpoint::reseal(&ck).unwrap();
    let o = sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]);
    assert_fails(
        &o,
        1,
        &[
            "ck/model.safetensors: the weights do not match the model in config.json (hidden widths [256])",
            "unused tensors [\"hidden.1.bias\", \"hidden.1.weight\"]",
        ],
    );
    assert!(o.stdout.is_empty(), "printed numbers");
}

#[test]
fn bad_input_exits_non_zero_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sim-eval"))
        .args(["train", "--out", dir.path().join("x").to_str().unwrap()])
        .env_remove("NUSCENES_DATAROOT")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("NUSCENES_DATAROOT"), "{}", stderr(&o));
    assert!(!dir.path().join("x").exists(), "no partial output");

    let o = sim_eval(&["run", "no-such-scenario"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown scenario \"no-such-scenario\"")
            && stderr(&o).contains("nuscenes-mini-val"),
        "{}",
        stderr(&o)
    );

    let o = sim_eval(&[
        "train",
        "--dataroot",
        "/nonexistent/nuscenes",
        "--out",
        "/tmp/never",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("/nonexistent/nuscenes"),
        "{}",
        stderr(&o)
    );

    let o = sim_eval(&["train", "--version", "v9.9", "--out", "/tmp/never"]);
    assert!(
        !o.status.success() && stderr(&o).contains("v9.9"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn run_writes_report_and_plot_and_refuses_an_unwritable_folder() {
    let dir = tempfile::tempdir().unwrap();
    let reports = dir.path().join("reports");
    let o = sim_eval(&[
        "run",
        "expert-replay",
        "--reports",
        reports.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("expert-log") && table.contains("d mean"),
        "{table}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(reports.join("expert-replay.json")).unwrap())
            .unwrap();
    assert_eq!(json["attribution"], "nuScenes, Motional, CC BY-NC-SA 4.0");
    assert_eq!(
        json["planners"][0]["episodes"].as_array().unwrap().len(),
        39
    );
    let png = std::fs::read(reports.join("expert-replay.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let split = std::fs::read(reports.join("expert-replay-split.png")).unwrap();
    assert_eq!(&split[..8], b"\x89PNG\r\n\x1a\n");
    let mut leftovers: Vec<_> = std::fs::read_dir(&reports)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    leftovers.sort();
    assert_eq!(
        leftovers,
        [
            "expert-replay-split.png",
            "expert-replay.json",
            "expert-replay.png"
        ],
        "no temporary files are left behind"
    );

    let blocker = dir.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let o = sim_eval(&[
        "run",
        "expert-replay",
        "--reports",
        blocker.join("sub").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("sub"), "{}", stderr(&o));
}
