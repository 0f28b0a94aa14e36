//! Deterministic shards (`--shard k/N`) and their merge (`sim-eval merge`).
//!
//! A run's work is numbered the same way in every process: its training jobs (row variant ×
//! seed × fold, in that order) and its batches of episodes (row × seed × driver × side).
//! Shard k of N trains the jobs j with j mod N = k − 1 and drives the batches of the planners
//! it trained, plus the untrained rows' batches (baselines, the expert) with batch index mod
//! N = k − 1. It writes what it collected to a shard file; `merge` checks that the files
//! are one complete set (same format, scenario, scenario file, binary, N; every shard once)
//! and scores the union with the code an unsharded run uses, so the report is the same, byte
//! for byte, whatever N (tested with 1, 2 and 3).

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Shard `index` (1-based) of `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole run.
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// Whether work unit `unit` is this shard's.
    pub fn owns(self, unit: usize) -> bool {
        unit % self.count == self.index - 1
    }
    pub fn is_all(self) -> bool {
        self.count == 1
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    /// `k/N` with 1 ≤ k ≤ N.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| format!("--shard {s:?}: expected k/N, e.g. 1/3"))?;
        let parse = |v: &str, what: &str| {
            v.trim().parse::<usize>().map_err(|_| {
                format!(
                    "--shard {s:?}: the {what} {v:?} is not a whole number (expected k/N, e.g. 1/3)"
                )
            })
        };
        let (index, count) = (parse(k, "shard index")?, parse(n, "shard count")?);
        if count == 0 {
            return Err(format!("--shard {s:?}: the shard count must be at least 1"));
        }
        if !(1..=count).contains(&index) {
            return Err(format!(
                "--shard {s:?}: the shard index must be within 1..={count} (shards are numbered from 1)"
            ));
        }
        Ok(Shard { index, count })
    }
}

/// SHA-256 of the running binary: shards of different builds must not be merged.
pub fn binary_id() -> Result<String> {
    static ID: std::sync::OnceLock<std::result::Result<String, String>> =
        std::sync::OnceLock::new();
    ID.get_or_init(|| {
        let exe = std::env::current_exe().map_err(|e| format!("cannot locate the binary: {e}"))?;
        let bytes = std::fs::read(&exe)
            .map_err(|e| format!("cannot read the binary {}: {e}", exe.display()))?;
        use sha2::Digest;
        Ok(crate::util::hash::hex(&sha2::Sha256::digest(&bytes)))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// The shard file of scenario `name`, shard `shard`, in `dir`.
pub fn shard_path(dir: &Path, name: &str, shard: Shard) -> PathBuf {
    dir.join(format!(
        "{name}.shard-{}-of-{}.json",
        shard.index, shard.count
    ))
}

/// What every shard file starts with: what must agree before shards are merged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardHeader {
    pub format: String,
    /// `run`, `compare` or `check`.
    pub kind: String,
    /// The scenario (`compare`: the command line's settings, `check`: the scenario list).
    pub name: String,
    /// SHA-256 of the scenario file (`compare`, `check`: of the settings).
    pub spec_hash: String,
    pub binary: String,
    pub shard: Shard,
}

/// Format tag of shard files.
pub const SHARD_FORMAT: &str = "sim-eval-shard-v1";

impl ShardHeader {
    pub fn new(kind: &str, name: &str, spec_hash: &str, shard: Shard) -> Result<Self> {
        Ok(ShardHeader {
            format: SHARD_FORMAT.into(),
            kind: kind.into(),
            name: name.into(),
            spec_hash: spec_hash.into(),
            binary: binary_id()?,
            shard,
        })
    }
}

/// Read shard files (each a `{"header": …, …}` JSON object), check they are one complete set
/// of one run, and return them ordered by shard index. Errors name the file and the
/// mismatch: another format, kind, scenario, scenario file, binary or shard count, a shard
/// twice or missing.
pub fn read_set<T: for<'de> Deserialize<'de>>(
    paths: &[PathBuf],
    header_of: impl Fn(&T) -> &ShardHeader,
) -> Result<Vec<T>> {
    if paths.is_empty() {
        bail!("merge: no shard files given");
    }
    let mut files: Vec<(PathBuf, T)> = Vec::new();
    for p in paths {
        let bytes =
            std::fs::read(p).with_context(|| format!("cannot read shard file {}", p.display()))?;
        let head: serde_json::Value = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not a JSON shard file", p.display()))?;
        let format = head
            .get("header")
            .and_then(|h| h.get("format"))
            .and_then(|f| f.as_str())
            .unwrap_or("");
        if format != SHARD_FORMAT {
            bail!(
                "{}: not a {SHARD_FORMAT} shard file (format {format:?})",
                p.display()
            );
        }
        let f: T = serde_json::from_value(head)
            .with_context(|| format!("{}: malformed shard file", p.display()))?;
        files.push((p.clone(), f));
    }
    let (p0, first) = &files[0];
    let h0 = header_of(first).clone();
    for (p, f) in &files[1..] {
        let h = header_of(f);
        let mismatch = |what: &str, a: &str, b: &str| {
            anyhow::anyhow!(
                "merge: {} and {} are shards of different {what}s ({a} vs {b}); refusing to mix them",
                p0.display(),
                p.display()
            )
        };
        if h.kind != h0.kind {
            return Err(mismatch("command", &h0.kind, &h.kind));
        }
        if h.name != h0.name {
            return Err(mismatch("scenario", &h0.name, &h.name));
        }
        if h.spec_hash != h0.spec_hash {
            return Err(mismatch(
                "scenario file",
                &h0.spec_hash[..12.min(h0.spec_hash.len())],
                &h.spec_hash[..12.min(h.spec_hash.len())],
            ));
        }
        if h.binary != h0.binary {
            return Err(mismatch(
                "sim-eval binarie",
                &h0.binary[..12.min(h0.binary.len())],
                &h.binary[..12.min(h.binary.len())],
            ));
        }
        if h.shard.count != h0.shard.count {
            return Err(mismatch(
                "shard count",
                &h0.shard.count.to_string(),
                &h.shard.count.to_string(),
            ));
        }
    }
    let n = h0.shard.count;
    let mut slots: Vec<Option<(PathBuf, T)>> = (0..n).map(|_| None).collect();
    for (p, f) in files {
        let k = header_of(&f).shard.index;
        if let Some((q, _)) = &slots[k - 1] {
            bail!(
                "merge: {} and {} are both shard {k}/{n} of {}",
                q.display(),
                p.display(),
                h0.name
            );
        }
        slots[k - 1] = Some((p, f));
    }
    let missing: Vec<String> = slots
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_none())
        .map(|(k, _)| format!("{}/{n}", k + 1))
        .collect();
    if !missing.is_empty() {
        bail!(
            "merge: shard(s) {} of {} are missing; a partial merge would look complete",
            missing.join(", "),
            h0.name
        );
    }
    Ok(slots.into_iter().map(|s| s.expect("checked").1).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_partition() {
        let s: Shard = "2/3".parse().unwrap();
        assert_eq!((s.index, s.count), (2, 3));
        assert_eq!(
            (0..9).filter(|&u| s.owns(u)).collect::<Vec<_>>(),
            vec![1, 4, 7]
        );
        for (bad, want) in [
            ("3/2", "within 1..=2"),
            ("0/0", "at least 1"),
            ("a/b", "not a whole number"),
            ("0/2", "within 1..=2"),
            ("2", "expected k/N"),
        ] {
            let e = bad.parse::<Shard>().unwrap_err();
            assert!(e.contains(want), "{bad}: {e}");
        }
        assert!(Shard::ALL.owns(17));
    }
}
