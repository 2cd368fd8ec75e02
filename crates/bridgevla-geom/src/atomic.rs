//! Crash-safe replacement of files and folders, shared by every stage that writes.
//!
//! A `kill -9` (or a power cut) between any two filesystem steps leaves either the old
//! content or the new one, never a mix and never neither:
//!
//! - a file is written to a hidden sibling `.NAME.partial`, flushed to disk, then renamed
//!   over `NAME` (rename is atomic on one filesystem);
//! - a folder is filled as `NAME.partial`, sealed by renaming it to `NAME.new` (so a
//!   `.new` folder is always complete), then swapped in: `NAME` -> `NAME.old`,
//!   `NAME.new` -> `NAME`, `NAME.old` removed. [`recover_dir`] finishes (or undoes) a swap
//!   that was interrupted, keeping the newest complete folder.
//!
//! Each step is announced to a hook first ([`Step`]); the tests make the hook fail at
//! every step in turn, which stops the work there exactly as a kill would.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The filesystem steps of a replacement, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Writing the new content under its `.partial` name.
    WritePartial,
    /// Renaming a written file over the target.
    RenameFile,
    /// Renaming a filled folder `.partial` -> `.new` (from here on the new state wins).
    Seal,
    /// Removing a stale `.old` folder left by an earlier interrupted swap.
    RemoveStaleOld,
    /// Renaming the current folder aside to `.old`.
    MoveAside,
    /// Renaming `.new` to the target.
    Install,
    /// Removing the `.old` folder.
    RemoveOld,
}

/// A hook called before each [`Step`]; an error stops the replacement there, leaving the
/// files as a kill at that point would.
pub type Hook<'a> = &'a mut dyn FnMut(Step) -> io::Result<()>;

/// The hook of normal operation: every step goes ahead.
pub fn no_faults(_: Step) -> io::Result<()> {
    Ok(())
}

/// A hook that fails at its `n`-th step (counting from 1), as a `kill -9` there would:
/// for fault-injection tests, here and in the stages that use this module.
pub fn kill_at(n: usize) -> impl FnMut(Step) -> io::Result<()> {
    let mut calls = 0;
    move |_| {
        calls += 1;
        if calls == n {
            Err(io::Error::other("killed (injected fault)"))
        } else {
            Ok(())
        }
    }
}

fn with_path(path: &Path, e: io::Error) -> io::Error {
    io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

fn sibling(path: &Path, prefix: &str, suffix: &str) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    path.with_file_name(format!("{prefix}{name}{suffix}"))
}

/// Replaces the file `path` with `bytes`.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_with(path, |w| w.write_all(bytes))
}

/// Replaces the file `path` with what `fill` writes; on any error `path` is untouched.
pub fn write_with(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
) -> io::Result<()> {
    write_with_hook(path, fill, &mut no_faults)
}

/// [`write_with`], announcing each step to `hook`.
pub fn write_with_hook(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
    hook: Hook,
) -> io::Result<()> {
    let partial = sibling(path, ".", ".partial");
    hook(Step::WritePartial)?;
    let file = File::create(&partial).map_err(|e| with_path(&partial, e))?;
    let mut w = BufWriter::new(file);
    fill(&mut w).map_err(|e| with_path(&partial, e))?;
    let file = w
        .into_inner()
        .map_err(|e| with_path(&partial, e.into_error()))?;
    file.sync_all().map_err(|e| with_path(&partial, e))?;
    hook(Step::RenameFile)?;
    std::fs::rename(&partial, path).map_err(|e| with_path(path, e))
}

/// Where the folder `target`'s replacement is filled, sealed and set aside.
struct DirNames {
    partial: PathBuf,
    new: PathBuf,
    old: PathBuf,
}

impl DirNames {
    fn of(target: &Path) -> Self {
        Self {
            partial: sibling(target, "", ".partial"),
            new: sibling(target, "", ".new"),
            old: sibling(target, "", ".old"),
        }
    }
}

fn remove_dir(path: &Path) -> io::Result<()> {
    match std::fs::remove_dir_all(path) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(with_path(path, e)),
        _ => Ok(()),
    }
}

fn rename(from: &Path, to: &Path) -> io::Result<()> {
    std::fs::rename(from, to).map_err(|e| with_path(from, e))
}

/// Replaces the folder `target` with one that `fill` writes into the folder it is given
/// (created empty). On an error in `fill` the old folder is untouched.
pub fn replace_dir<E: From<io::Error>>(
    target: &Path,
    fill: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    replace_dir_with_hook(target, fill, &mut no_faults)
}

/// [`replace_dir`], announcing each step to `hook`.
pub fn replace_dir_with_hook<E: From<io::Error>>(
    target: &Path,
    fill: impl FnOnce(&Path) -> Result<(), E>,
    hook: Hook,
) -> Result<(), E> {
    let names = DirNames::of(target);
    recover_dir(target)?;
    hook(Step::WritePartial)?;
    std::fs::create_dir_all(&names.partial).map_err(|e| with_path(&names.partial, e))?;
    fill(&names.partial)?;
    hook(Step::Seal)?;
    rename(&names.partial, &names.new)?;
    install(target, &names, hook)?;
    Ok(())
}

/// Swaps a sealed `.new` folder in for `target`.
fn install(target: &Path, names: &DirNames, hook: Hook) -> io::Result<()> {
    if target.exists() {
        if names.old.exists() {
            hook(Step::RemoveStaleOld)?;
            remove_dir(&names.old)?;
        }
        hook(Step::MoveAside)?;
        rename(target, &names.old)?;
    }
    hook(Step::Install)?;
    rename(&names.new, target)?;
    hook(Step::RemoveOld)?;
    remove_dir(&names.old)
}

/// Brings `target` to the newest complete state an interrupted [`replace_dir`] left: a
/// sealed `.new` folder is installed, a `.partial` one removed, and a folder moved aside
/// with nothing installed after it is moved back. Returns whether `target` exists.
pub fn recover_dir(target: &Path) -> io::Result<bool> {
    let names = DirNames::of(target);
    remove_dir(&names.partial)?;
    if names.new.is_dir() {
        install(target, &names, &mut no_faults)?;
    } else if !target.exists() && names.old.is_dir() {
        rename(&names.old, target)?;
    } else {
        remove_dir(&names.old)?;
    }
    Ok(target.is_dir())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fill_with(text: &'static str) -> impl FnOnce(&Path) -> io::Result<()> {
        move |dir| {
            std::fs::write(dir.join("a"), text)?;
            std::fs::write(dir.join("b"), text)
        }
    }

    fn read(dir: &Path) -> String {
        let a = std::fs::read_to_string(dir.join("a")).unwrap();
        assert_eq!(a, std::fs::read_to_string(dir.join("b")).unwrap(), "mixed");
        a
    }

    #[test]
    fn a_kill_at_any_step_of_a_folder_swap_keeps_a_whole_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let target = root.join("checkpoint");
        let mut killed_steps = 0;
        for n in 1.. {
            replace_dir(&target, fill_with("old")).unwrap();
            let result = replace_dir_with_hook(&target, fill_with("new"), &mut kill_at(n));
            if result.is_ok() {
                assert_eq!(read(&target), "new");
                break;
            }
            killed_steps += 1;
            assert!(
                recover_dir(&target).unwrap(),
                "kill at call {n} lost the folder"
            );
            let after = read(&target);
            // Before the seal the old folder is the newest whole one, after it the new.
            let sealed = n > 2;
            assert_eq!(
                after,
                if sealed { "new" } else { "old" },
                "kill at call {n}"
            );
            let left: Vec<_> = std::fs::read_dir(&root).unwrap().collect();
            assert_eq!(left.len(), 1, "kill at call {n} left {left:?}");
        }
        // WritePartial, Seal, MoveAside, Install, RemoveOld.
        assert_eq!(killed_steps, 5);
    }

    #[test]
    fn a_folder_moved_aside_without_a_new_one_is_moved_back() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let target = root.join("c");
        replace_dir(&target, fill_with("old")).unwrap();
        std::fs::rename(&target, root.join("c.old")).unwrap();
        std::fs::create_dir_all(root.join("c.partial")).unwrap();
        assert!(recover_dir(&target).unwrap());
        assert_eq!(read(&target), "old");
        assert!(!root.join("c.partial").exists());
        assert!(!recover_dir(&root.join("none")).unwrap());
    }

    #[test]
    fn a_kill_at_any_step_of_a_file_write_keeps_a_whole_file() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let path = root.join("metrics.jsonl");
        for n in 1..=2 {
            write(&path, b"old\nold\n").unwrap();
            let r = write_with_hook(&path, |w| w.write_all(b"new\n"), &mut kill_at(n));
            assert!(r.is_err());
            assert_eq!(std::fs::read_to_string(&path).unwrap(), "old\nold\n");
        }
        write_with_hook(&path, |w| w.write_all(b"new\n"), &mut kill_at(3)).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new\n");
        // A fill that fails leaves the old file.
        let r = write_with(&path, |_| Err(io::Error::other("encoder failed")));
        assert!(r.unwrap_err().to_string().contains("encoder failed"));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new\n");
    }
}
