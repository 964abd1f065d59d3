//! The control socket: in a folder only the user can enter, mode 0600, a stale one from a
//! crashed daemon replaced, a live one left alone.

use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;

use super::DaemonError;

fn socket_err(path: &Path, reason: impl Into<String>) -> DaemonError {
    DaemonError::Socket {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Binds `path` (see the module notes).
pub fn bind(path: &Path) -> Result<UnixListener, DaemonError> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.exists() {
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode_0700()
            .create(dir)
            .map_err(|source| DaemonError::Io {
                what: "cannot create the socket's folder",
                path: dir.to_path_buf(),
                source,
            })?;
    }
    let meta = std::fs::metadata(dir).map_err(|source| DaemonError::Io {
        what: "cannot read the socket's folder",
        path: dir.to_path_buf(),
        source,
    })?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(socket_err(
            path,
            format!(
                "its folder {} has mode {mode:o}: others could reach the socket; use a folder only you can enter (mode 700), e.g. under $XDG_RUNTIME_DIR",
                dir.display()
            ),
        ));
    }
    if let Ok(m) = std::fs::symlink_metadata(path) {
        if !m.file_type().is_socket() {
            return Err(socket_err(path, "exists and is not a socket: not removed"));
        }
        match UnixStream::connect(path) {
            Ok(_) => {
                return Err(socket_err(
                    path,
                    "another skinrig daemon is listening on it (stop it first, or use another --socket)",
                ))
            }
            Err(_) => {
                // Nobody answers: a daemon that crashed left it.
                std::fs::remove_file(path).map_err(|source| DaemonError::Io {
                    what: "cannot remove the stale socket",
                    path: path.to_path_buf(),
                    source,
                })?;
                tracing::info!("removed the stale socket {}", path.display());
            }
        }
    }
    let listener = UnixListener::bind(path).map_err(|source| DaemonError::Io {
        what: "cannot listen on",
        path: path.to_path_buf(),
        source,
    })?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(|source| {
        DaemonError::Io {
            what: "cannot restrict the socket",
            path: path.to_path_buf(),
            source,
        }
    })?;
    Ok(listener)
}

trait Mode0700 {
    fn mode_0700(&mut self) -> &mut Self;
}

impl Mode0700 for std::fs::DirBuilder {
    fn mode_0700(&mut self) -> &mut Self {
        std::os::unix::fs::DirBuilderExt::mode(self, 0o700)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_others_can_enter_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let open = tmp.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
        let e = bind(&open.join("s.sock")).unwrap_err().to_string();
        assert!(e.contains("mode 755"), "{e}");
    }

    #[test]
    fn the_socket_is_0600_a_live_one_is_kept_a_stale_one_replaced() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run").join("s.sock");
        let live = bind(&path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let dir_mode = std::fs::metadata(path.parent().unwrap())
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(dir_mode, 0o700);
        let e = bind(&path).unwrap_err().to_string();
        assert!(e.contains("another skinrig daemon"), "{e}");
        drop(live);
        // The file stays behind, as after a crash: replaced.
        assert!(path.exists());
        assert!(bind(&path).is_ok());
        // Not a socket: left alone.
        let file = tmp.path().join("run").join("plain");
        std::fs::write(&file, b"data").unwrap();
        let e = bind(&file).unwrap_err().to_string();
        assert!(e.contains("not a socket"), "{e}");
        assert_eq!(std::fs::read(&file).unwrap(), b"data");
    }
}
