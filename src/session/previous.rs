//! Keeping the results a command replaces in a session folder: they move, whole, into a new
//! `previous/<n>/` (n one more than the highest there), and the manifest records what moved
//! where, so that a refit never leaves the folder without a trace of the fit before it.

use std::path::Path;

use super::error::SessionError;
use super::layout::PREVIOUS_DIR;
use super::manifest::{unix_now_s, SupersededRecord};
use crate::io::IoLayerError;

/// Moves the files at the top of `dir` that `is_output` picks into a new `previous/<n>/` and
/// returns the record of it (`by`: the command replacing them); `None` when there is none.
pub(crate) fn set_aside(
    dir: &Path,
    by: &str,
    is_output: impl Fn(&str) -> bool,
) -> Result<Option<SupersededRecord>, SessionError> {
    let list_err = |source| IoLayerError::Io {
        path: dir.to_path_buf(),
        action: "list",
        source,
    };
    let mut files: Vec<String> = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(list_err)? {
        let entry = entry.map_err(list_err)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.file_type().is_ok_and(|t| t.is_file()) && is_output(&name) {
            files.push(name);
        }
    }
    if files.is_empty() {
        return Ok(None);
    }
    files.sort();
    let kept_in = new_previous_dir(dir)?;
    for name in &files {
        let (from, to) = (dir.join(name), dir.join(&kept_in).join(name));
        std::fs::rename(&from, &to).map_err(|source| IoLayerError::Io {
            path: from.clone(),
            action: "move aside",
            source,
        })?;
    }
    Ok(Some(SupersededRecord {
        unix_s: unix_now_s(),
        by: by.to_string(),
        kept_in,
        files,
    }))
}

/// Creates `previous/<n>` in `dir`, n one more than the highest number there, and returns it
/// relative to `dir`. `create_dir` (not `_all`) claims the number: a folder another process
/// made first is skipped.
fn new_previous_dir(dir: &Path) -> Result<String, SessionError> {
    let root = dir.join(PREVIOUS_DIR);
    std::fs::create_dir_all(&root).map_err(super::error::io_err(&root))?;
    let highest = std::fs::read_dir(&root)
        .map_err(super::error::io_err(&root))?
        .flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()))
        .max()
        .unwrap_or(0);
    let mut n = highest.saturating_add(1);
    loop {
        let rel = format!("{PREVIOUS_DIR}/{n}");
        match std::fs::create_dir(dir.join(&rel)) {
            Ok(()) => return Ok(rel),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < u32::MAX => n += 1,
            Err(e) => return Err(super::error::io_err(&dir.join(&rel))(e).into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_set_aside_gets_the_next_folder_and_only_the_picked_files_move() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        std::fs::write(d.join("fit.json"), "1").unwrap();
        std::fs::write(d.join("profile.csv"), "p").unwrap();
        let pick = |n: &str| n == "fit.json";
        let first = set_aside(d, "fit --session", pick).unwrap().unwrap();
        assert_eq!(first.kept_in, "previous/1");
        assert_eq!(first.files, ["fit.json"]);
        assert_eq!(
            std::fs::read_to_string(d.join("previous/1/fit.json")).unwrap(),
            "1"
        );
        assert!(d.join("profile.csv").is_file() && !d.join("fit.json").exists());
        assert!(set_aside(d, "fit --session", pick).unwrap().is_none());
        std::fs::write(d.join("fit.json"), "2").unwrap();
        std::fs::create_dir(d.join("previous/7")).unwrap();
        let next = set_aside(d, "fit --session", pick).unwrap().unwrap();
        assert_eq!(next.kept_in, "previous/8");
    }
}
