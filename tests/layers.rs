//! The stages of `src/` import only from the stages below them (see `src/lib.rs` and
//! docs/architecture.md). This test reads every source file and fails on an upward import.

use std::path::Path;

/// Bottom to top.
const LAYERS: [&str; 11] = [
    "util",
    "map",
    "data",
    "observation",
    "planner",
    "sim",
    "metrics",
    "learn",
    "output",
    "eval",
    "cli",
];

fn rank(layer: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == layer)
}

fn files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Every `crate::<layer>` a file uses outside comments.
fn imports(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let tail = &rest[i + "crate::".len()..];
            let name: String = tail
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            out.push((n + 1, name));
            rest = &tail[..];
        }
        // `use super::super::…` is not used in this crate; `super::` stays within a folder.
    }
    out
}

#[test]
fn imports_only_go_down_the_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut all = Vec::new();
    files(&src, &mut all);
    let mut bad = Vec::new();
    let mut checked = 0;
    for f in &all {
        let rel = f.strip_prefix(&src).unwrap();
        let Some(top) = rel.components().next() else {
            continue;
        };
        let top = top.as_os_str().to_string_lossy();
        let Some(own) = rank(&top) else {
            continue; // lib.rs, main.rs
        };
        let text = std::fs::read_to_string(f).unwrap();
        for (line, name) in imports(&text) {
            checked += 1;
            match rank(&name) {
                Some(r) if r <= own => {}
                Some(_) => bad.push(format!(
                    "{}:{line}: {top} imports crate::{name}",
                    rel.display()
                )),
                None => bad.push(format!(
                    "{}:{line}: crate::{name} is not a layer",
                    rel.display()
                )),
            }
        }
    }
    assert!(
        checked > 100,
        "only {checked} imports found: is the scan broken?"
    );
    assert!(bad.is_empty(), "upward imports:\n{}", bad.join("\n"));
}

#[test]
fn the_scan_sees_an_upward_import() {
    let found =
        imports("use crate::eval::run;\n// crate::cli in a comment\nlet x = crate::sim::SIM_DT;");
    let names: Vec<&str> = found.iter().map(|(_, n)| n.as_str()).collect();
    assert_eq!(names, vec!["eval", "sim"]);
}
