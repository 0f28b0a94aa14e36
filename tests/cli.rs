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
    for f in ["model.safetensors", "config.json", "metrics.json"] {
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
    std::fs::write(ck.join("config.json"), b"{ \"format\": ").unwrap();
    let e = stderr(&sim_eval(&["eval", "--checkpoint", ck.to_str().unwrap()]));
    assert!(e.contains("config.json") && e.contains("line 1"), "{e}");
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
    let leftovers: Vec<_> = std::fs::read_dir(&reports)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 2, "{leftovers:?}");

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
