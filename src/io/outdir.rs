//! Output folders: a command writes its results into a folder of their own, so they never
//! replace another command's results or mix with another run's (docs/cli.md, "Output
//! folders").

use std::path::{Path, PathBuf};

use super::IoLayerError;

/// Files an output-folder refusal names before it stops listing.
const LISTED_FILES: usize = 5;

/// Refuses `dir` if it holds any file (empty subfolders do not count: a run that stopped
/// before writing anything leaves nothing to lose); a folder that does not exist is fine.
/// Nothing is created.
pub fn check_output_dir(dir: &Path) -> Result<(), IoLayerError> {
    let mut found = Vec::new();
    collect_files(dir, dir, LISTED_FILES + 1, &mut found)?;
    if found.is_empty() {
        return Ok(());
    }
    let more = found.len() > LISTED_FILES;
    found.truncate(LISTED_FILES);
    let mut listed = found.join(", ");
    if more {
        listed.push_str(", …");
    }
    Err(IoLayerError::FolderNotEmpty {
        path: dir.to_path_buf(),
        listed,
    })
}

/// [`check_output_dir`], then creates `dir` (and its parents) if it does not exist.
pub fn claim_output_dir(dir: &Path) -> Result<(), IoLayerError> {
    check_output_dir(dir)?;
    std::fs::create_dir_all(dir).map_err(|source| IoLayerError::Io {
        path: dir.to_path_buf(),
        action: "create directory",
        source,
    })
}

/// Whether `a` and `b` name the same existing folder (through links and `..`).
pub fn same_dir(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// Up to `limit` files under `d`, relative to `root`, in name order depth first.
fn collect_files(
    root: &Path,
    d: &Path,
    limit: usize,
    found: &mut Vec<String>,
) -> Result<(), IoLayerError> {
    let entries = match std::fs::read_dir(d) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && d == root => return Ok(()),
        Err(source) => {
            return Err(IoLayerError::Io {
                path: d.to_path_buf(),
                action: "list",
                source,
            })
        }
    };
    let mut entries: Vec<(PathBuf, bool)> = entries
        .flatten()
        .map(|e| {
            let dir = e.file_type().is_ok_and(|t| t.is_dir());
            (e.path(), dir)
        })
        .collect();
    entries.sort();
    for (path, is_dir) in entries {
        if found.len() >= limit {
            break;
        }
        if is_dir {
            collect_files(root, &path, limit, found)?;
        } else {
            let rel = path.strip_prefix(root).unwrap_or(&path);
            found.push(rel.to_string_lossy().into_owned());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_or_empty_folder_is_taken_and_one_with_files_is_refused() {
        let t = tempfile::tempdir().unwrap();
        let fresh = t.path().join("new/deeper");
        claim_output_dir(&fresh).unwrap();
        assert!(fresh.is_dir());
        std::fs::create_dir(fresh.join("empty")).unwrap();
        claim_output_dir(&fresh).unwrap();

        std::fs::write(fresh.join("empty/b.txt"), "b").unwrap();
        for k in 0..7 {
            std::fs::write(fresh.join(format!("a{k}.txt")), "a").unwrap();
        }
        let e = check_output_dir(&fresh).unwrap_err().to_string();
        assert!(e.contains(&fresh.display().to_string()), "{e}");
        assert!(
            e.contains("a0.txt, a1.txt") && e.ends_with("empty it)"),
            "{e}"
        );
        assert!(e.contains("a4.txt, …") && !e.contains("a5.txt"), "{e}");
    }

    #[test]
    fn same_dir_sees_through_dot_dot() {
        let t = tempfile::tempdir().unwrap();
        let a = t.path().join("a");
        std::fs::create_dir(&a).unwrap();
        assert!(same_dir(&a, &a.join("..").join("a")));
        assert!(!same_dir(&a, t.path()));
        assert!(!same_dir(&a, &t.path().join("missing")));
    }
}
