//! Atomic file output: write to a temporary file beside the target, then rename.
//!
//! A temporary file (or folder, [`write_dir_atomic`]) is named
//! `.<target name>.<pid>.<start>.<seq>.tmp`: the writer's process id, that process's start
//! time (clock ticks since boot, from `/proc/self/stat`; 0 where unknown), and a counter
//! that keeps two threads of one process apart (a PNG's gets `.png` appended). A writer killed before its rename leaves it
//! behind; the next write into the same folder removes every such entry whose process is
//! gone ([`remove_orphans`]): its pid is not running, or is running with another start time
//! (the pid was reused). Entries of live processes, and names that do not parse, are kept.
//! Temporary files of older builds (`.<name>.<pid>.tmp`) are removed when no process has
//! that pid.

use anyhow::{Context, Result, bail};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static SEQ: AtomicU64 = AtomicU64::new(0);

/// Start time of a process (field 22 of `/proc/<pid>/stat`, clock ticks since boot), or
/// `None` when there is no such process (or no `/proc`).
fn process_start(pid: &str) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: split after it.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(19)?.parse().ok()
}

fn own_start() -> u64 {
    static START: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *START.get_or_init(|| process_start("self").unwrap_or(0))
}

/// Temporary path beside `path` (same directory, so the rename is atomic), unique to this
/// process and call.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(
        ".{name}.{}.{}.{}.tmp",
        std::process::id(),
        own_start(),
        SEQ.fetch_add(1, Ordering::Relaxed)
    ))
}

/// Whether the writer of temporary entry `file_name` is known to be gone (see the module
/// docs); `None` when the name is not one of ours.
fn orphaned(file_name: &str) -> Option<bool> {
    // (`output::plot` appends `.png`, since its backend picks the format from the name.)
    let inner = file_name.strip_prefix('.')?;
    let inner = inner
        .strip_suffix(".tmp")
        .or_else(|| inner.strip_suffix(".tmp.png"))?;
    let parts: Vec<&str> = inner.rsplitn(4, '.').collect();
    let numeric = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    let proc_root = Path::new("/proc/self/stat").is_file();
    if !proc_root {
        return Some(false); // no way to tell: keep it
    }
    // `.name.pid.start.seq.tmp`
    if parts.len() == 4
        && numeric(parts[0])
        && numeric(parts[1])
        && numeric(parts[2])
        && !parts[3].is_empty()
    {
        let (pid, start) = (parts[2], parts[1].parse::<u64>().ok()?);
        return Some(match process_start(pid) {
            None => true,
            Some(s) => start != 0 && s != start,
        });
    }
    // `.name.pid.tmp` (older builds): only when no process has the pid.
    let (name, pid) = inner.rsplit_once('.')?;
    if name.is_empty() || !numeric(pid) {
        return None;
    }
    Some(process_start(pid).is_none())
}

/// Remove the temporary entries in `dir` left by writers that are gone (see the module
/// docs). Errors are ignored: cleaning up never fails a write.
pub fn remove_orphans(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        if orphaned(name) != Some(true) {
            continue;
        }
        let path = e.path();
        match e.file_type() {
            Ok(t) if t.is_dir() => {
                // Folders only in the new format (older builds wrote files only).
                if name.matches('.').count() >= 5 {
                    let _ = std::fs::remove_dir_all(&path);
                }
            }
            Ok(_) => {
                let _ = std::fs::remove_file(&path);
            }
            Err(_) => {}
        }
    }
}

/// Create the parent folder of `path` and clean its orphaned temporary entries.
fn prepare_parent(path: &Path) -> Result<()> {
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create directory {}", dir.display()))?;
            dir
        }
        None => Path::new("."),
    };
    remove_orphans(dir);
    Ok(())
}

/// Write `bytes` to `path` atomically, creating parent directories. On any error the target
/// is untouched and the temporary file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes).map_err(Into::into))
}

/// Like [`write_atomic`], with a closure that streams into the temporary file. Every error
/// (a full disk included) names `path`.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> Result<()>,
) -> Result<()> {
    prepare_parent(path)?;
    let tmp = temp_path(path);
    let result = (|| -> Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        fill(&mut f)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    })()
    .with_context(|| format!("cannot write {}", path.display()));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Pretty JSON with a trailing newline, written atomically.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut s = serde_json::to_string_pretty(value)
        .with_context(|| format!("cannot write {}", path.display()))?;
    s.push('\n');
    write_atomic(path, s.as_bytes())
}

/// Temporary path a streaming writer (e.g. a recording) should use before [`commit_temp`].
pub fn temp_for(path: &Path) -> Result<PathBuf> {
    prepare_parent(path)?;
    Ok(temp_path(path))
}

/// Rename a finished temporary file onto its target.
pub fn commit_temp(tmp: &Path, path: &Path) -> Result<()> {
    std::fs::rename(tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// The fault hook of [`write_dir_atomic`]: `SIM_EVAL_FAULT_DIR_WRITE=fail-after:N` makes it
/// return an error after writing N files of a folder, `abort-after:N` aborts the process
/// there (as a kill would), leaving the temporary folder behind. For the fault-injection
/// tests (`tests/faults.rs`); unset in normal use.
pub const FAULT_ENV: &str = "SIM_EVAL_FAULT_DIR_WRITE";

enum Fault {
    None,
    FailAfter(usize),
    AbortAfter(usize),
}

fn fault() -> Result<Fault> {
    let Some(v) = std::env::var_os(FAULT_ENV) else {
        return Ok(Fault::None);
    };
    let v = v.to_string_lossy();
    let parse = |n: &str| {
        n.parse::<usize>()
            .with_context(|| format!("{FAULT_ENV}={v:?}: expected fail-after:N or abort-after:N"))
    };
    if let Some(n) = v.strip_prefix("fail-after:") {
        Ok(Fault::FailAfter(parse(n)?))
    } else if let Some(n) = v.strip_prefix("abort-after:") {
        Ok(Fault::AbortAfter(parse(n)?))
    } else {
        bail!("{FAULT_ENV}={v:?}: expected fail-after:N or abort-after:N")
    }
}

/// The entries of folder `dir` that `allowed` does not list, or `None` when `dir` is absent.
fn foreign_entries(dir: &Path, allowed: &[&str]) -> Result<Option<Vec<String>>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", dir.display())),
    };
    let mut foreign = Vec::new();
    for e in entries {
        let name = e
            .with_context(|| format!("cannot read {}", dir.display()))?
            .file_name()
            .to_string_lossy()
            .into_owned();
        // A dead writer's temporary file (e.g. of an older build that wrote file by file)
        // goes with the folder.
        if !allowed.contains(&name.as_str()) && orphaned(&name) != Some(true) {
            foreign.push(name);
        }
    }
    foreign.sort();
    Ok(Some(foreign))
}

/// Swap folders `a` and `b` atomically (`renameat2(RENAME_EXCHANGE)` of glibc, which std
/// already links; no extra crate). `Ok(false)` when the file system or platform cannot.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::ffi::{CString, c_char, c_int, c_uint};
    use std::os::unix::ffi::OsStrExt;
    unsafe extern "C" {
        fn renameat2(
            olddirfd: c_int,
            oldpath: *const c_char,
            newdirfd: c_int,
            newpath: *const c_char,
            flags: c_uint,
        ) -> c_int;
    }
    const AT_FDCWD: c_int = -100;
    const RENAME_EXCHANGE: c_uint = 2;
    const EINVAL: i32 = 22;
    const ENOSYS: i32 = 38;
    const EOPNOTSUPP: i32 = 95;
    let ca = CString::new(a.as_os_str().as_bytes())?;
    let cb = CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths that outlive the call; the function only
    // reads them.
    let rc = unsafe {
        renameat2(
            AT_FDCWD,
            ca.as_ptr(),
            AT_FDCWD,
            cb.as_ptr(),
            RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(EINVAL | ENOSYS | EOPNOTSUPP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<bool> {
    Ok(false)
}

/// A rename that failed because the target folder exists (Linux says `ENOTEMPTY` or
/// `EEXIST` for a non-empty one).
fn is_exists(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::AlreadyExists | std::io::ErrorKind::DirectoryNotEmpty
    )
}

/// Write the folder `dir` as one unit: `files` (name, bytes) go into a temporary sibling
/// folder, each file synced, and that folder then replaces `dir` in one step — a rename
/// when `dir` is absent, else an atomic exchange (Linux `renameat2(RENAME_EXCHANGE)`; where
/// that is not available, the old folder is renamed away first, so that a reader sees the
/// old folder, no folder, or the new one, never a mix). The old folder is then removed.
/// Concurrent writers each swap in a complete folder; the last one stays.
///
/// An existing `dir` may only hold files named in `replaceable` (what this writer owns, e.g.
/// the files of an older checkpoint); anything else is an error naming the entry, and
/// nothing is changed. On any error `dir` is untouched and the temporary folder removed.
pub fn write_dir_atomic(dir: &Path, files: &[(&str, &[u8])], replaceable: &[&str]) -> Result<()> {
    let ctx = || format!("cannot write {}", dir.display());
    if dir.file_name().is_none() {
        bail!("cannot write {}: not a folder name", dir.display());
    }
    match std::fs::symlink_metadata(dir) {
        Ok(m) if !m.is_dir() => bail!(
            "cannot write {}: it exists and is not a folder",
            dir.display()
        ),
        _ => {}
    }
    if let Some(foreign) = foreign_entries(dir, replaceable)? {
        if !foreign.is_empty() {
            bail!(
                "cannot write {}: the folder holds {} that this writer did not make ({}); \
                 choose another folder or remove them",
                dir.display(),
                if foreign.len() == 1 {
                    "an entry"
                } else {
                    "entries"
                },
                foreign.join(", ")
            );
        }
    }
    let fault = fault()?;
    prepare_parent(dir)?;
    let tmp = temp_path(dir);
    let written = (|| -> Result<()> {
        std::fs::create_dir(&tmp)?;
        for (k, (name, bytes)) in files.iter().enumerate() {
            match fault {
                Fault::FailAfter(n) if k == n => {
                    bail!("fault injected by {FAULT_ENV} after {n} file(s)")
                }
                Fault::AbortAfter(n) if k == n => std::process::abort(),
                _ => {}
            }
            let mut f = std::fs::File::create(tmp.join(name))
                .with_context(|| format!("{}", dir.join(name).display()))?;
            f.write_all(bytes)
                .and_then(|()| f.sync_all())
                .with_context(|| format!("{}", dir.join(name).display()))?;
        }
        if let Fault::FailAfter(n) = fault {
            if n >= files.len() {
                bail!("fault injected by {FAULT_ENV} after {n} file(s)");
            }
        }
        // The folder's entries reach the disk before the folder is swapped in.
        std::fs::File::open(&tmp)?.sync_all()?;
        Ok(())
    })()
    .with_context(ctx);
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let swapped = swap_in(&tmp, dir).with_context(ctx);
    // After an exchange `tmp` holds the old folder; after a failure, the new one.
    let _ = std::fs::remove_dir_all(&tmp);
    swapped?;
    if let Some(parent) = dir.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(parent) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Put the folder `tmp` in the place of `dir` (see [`write_dir_atomic`]).
fn swap_in(tmp: &Path, dir: &Path) -> Result<()> {
    // Each failed try means another writer changed `dir` in between; a bound, so no hang.
    for _ in 0..1000 {
        match std::fs::rename(tmp, dir) {
            Ok(()) => return Ok(()),
            Err(e) if is_exists(&e) => {}
            Err(e) => return Err(e.into()),
        }
        match exchange(tmp, dir) {
            Ok(true) => return Ok(()),
            Ok(false) => {
                // No atomic exchange: move the old folder away, then rename.
                let away = temp_path(dir);
                match std::fs::rename(dir, &away) {
                    Ok(()) => {
                        let r = std::fs::rename(tmp, dir);
                        let _ = std::fs::remove_dir_all(&away);
                        match r {
                            Ok(()) => return Ok(()),
                            Err(e) if is_exists(&e) => {}
                            Err(e) => return Err(e.into()),
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => return Err(e.into()),
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e.into()),
        }
    }
    bail!("other writers kept replacing the folder; gave up after 1000 tries")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_parse_and_live_writers_are_kept() {
        let t = temp_path(Path::new("/x/report.json"));
        let name = t.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with(".report.json."), "{name}");
        assert_eq!(orphaned(name), Some(false), "our own file is live");
        assert_ne!(
            temp_path(Path::new("/x/report.json")),
            t,
            "two calls, two names"
        );
        // A pid that cannot exist (above pid_max), old and new formats.
        assert_eq!(orphaned(".report.json.4294967295.5.0.tmp"), Some(true));
        assert_eq!(orphaned(".report.json.4294967295.tmp"), Some(true));
        assert_eq!(orphaned(".r.png.4294967295.5.0.tmp.png"), Some(true));
        // Our pid with another start time: the pid was reused, the writer is gone.
        let pid = std::process::id();
        assert_eq!(
            orphaned(&format!(".a.{pid}.{}.0.tmp", own_start() + 1)),
            Some(true)
        );
        // Names that are not ours are left alone.
        for n in [
            ".tmp",
            "a.tmp",
            ".a.b.tmp",
            "..123.tmp",
            ".a.123.txt",
            "report.json",
        ] {
            assert_ne!(orphaned(n), Some(true), "{n}");
        }
    }

    #[test]
    fn orphans_of_dead_writers_are_removed_and_live_ones_kept() {
        let d = tempfile::tempdir().unwrap();
        let dead_file = d.path().join(".r.json.4294967295.tmp");
        let dead_dir = d.path().join(".ck.4294967295.7.0.tmp");
        let live = temp_path(&d.path().join("r.json"));
        let other = d.path().join(".notes.tmp");
        std::fs::write(&dead_file, b"x").unwrap();
        std::fs::create_dir(&dead_dir).unwrap();
        std::fs::write(dead_dir.join("model.safetensors"), b"x").unwrap();
        std::fs::write(&live, b"x").unwrap();
        std::fs::write(&other, b"x").unwrap();
        write_atomic(&d.path().join("r.json"), b"{}").unwrap();
        assert!(!dead_file.exists() && !dead_dir.exists());
        assert!(live.exists() && other.exists());
        assert_eq!(std::fs::read(d.path().join("r.json")).unwrap(), b"{}");
    }

    #[test]
    fn a_folder_is_replaced_as_one_unit_and_foreign_files_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let names = ["a", "b"];
        write_dir_atomic(&dir, &[("a", b"1"), ("b", b"1")], &names).unwrap();
        write_dir_atomic(&dir, &[("a", b"2"), ("b", b"2")], &names).unwrap();
        assert_eq!(std::fs::read(dir.join("a")).unwrap(), b"2");
        assert_eq!(std::fs::read(dir.join("b")).unwrap(), b"2");
        let left: Vec<_> = std::fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temporary folder left");
        std::fs::write(dir.join("notes.txt"), b"mine").unwrap();
        let e = format!(
            "{:#}",
            write_dir_atomic(&dir, &[("a", b"3")], &names).unwrap_err()
        );
        assert!(e.contains("notes.txt") && e.contains("ck"), "{e}");
        assert_eq!(std::fs::read(dir.join("a")).unwrap(), b"2");
        let file = d.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        let e = format!("{:#}", write_dir_atomic(&file, &[], &names).unwrap_err());
        assert!(e.contains("is not a folder"), "{e}");
    }

    #[test]
    fn a_full_disk_error_names_the_file() {
        // /dev/full answers every write with ENOSPC; write through a closure to it.
        let Ok(mut full) = std::fs::OpenOptions::new().write(true).open("/dev/full") else {
            return;
        };
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("out.json");
        let e = write_atomic_with(&target, |_| {
            full.write_all(&[0u8; 4096])?;
            full.flush()?;
            Ok(())
        })
        .unwrap_err();
        let e = format!("{e:#}");
        assert!(e.contains("out.json") && e.contains("No space left"), "{e}");
        assert!(!target.exists());
    }
}
