//! Private X servers for tests and demos, killed when dropped.
//!
//! The projector window and the screen-grab camera need an X server. Tests and demos start their
//! own, so they never draw on (or grab from) a user's desktop and never depend on `DISPLAY`:
//!
//! - [`XServer::xvfb`]: `Xvfb` (Debian package `xvfb`), one screen of the asked size, 24-bit
//!   TrueColor, `-nolisten tcp`. Its RandR shows exactly one output (`screen`) on one CRTC and no
//!   refresh rate; `xrandr --setmonitor` does not add a second monitor there (checked: the monitor
//!   list stays at one, and winit enumerates CRTCs anyway, not RandR 1.5 monitors).
//! - [`XServer::dummy_xorg`]: `Xorg` with the dummy video driver (Debian packages
//!   `xserver-xorg-core` and `xserver-xorg-video-dummy`, verified with 0.4.0 on X.Org 1.21.1.7),
//!   several monitors side by side. Dummy 0.4.0 has RandR 1.2 outputs `DUMMY0`..`DUMMY15`, each
//!   with its own CRTC; only `DUMMY0` is connected by default. What works, with no `xrandr`
//!   call afterwards, is the standard xf86 RandR 1.2 configuration written into `xorg.conf`:
//!   the `Device` section maps output `DUMMYi` to its own `Monitor` section
//!   (`Option "Monitor-DUMMYi" "moni"`), and each `Monitor` section carries a `Modeline` of the
//!   wanted size, `Option "PreferredMode"` naming it, `Option "Position" "x 0"` and
//!   `Option "Enable" "true"` (`Option "Primary" "true"` on the first). The `Screen` section's
//!   `Virtual` is the bounding box and `VideoRam` is sized to fit it. `xrandr --listmonitors`
//!   then lists every monitor at its own position (e.g. `DUMMY0 1280x720+0+0` and
//!   `DUMMY1 800x600+1280+0`; also checked: 3840x2160 + 1920x1080), and RandR
//!   `GetScreenResourcesCurrent` / `GetCrtcInfo` show one enabled CRTC with one output per
//!   monitor, a 60 Hz mode, the first output primary: what winit 0.30's X11 backend
//!   enumerates (one monitor per CRTC with a size and an output). (Adding
//!   the monitors at run time also works: `xrandr --newmode`, `--addmode DUMMY1 <mode>`,
//!   `--output DUMMY1 --mode <mode> --right-of DUMMY0`.) Xorg runs as an ordinary user here
//!   (the dummy driver needs no device access); `-config`/`-configdir`/`-logfile` take absolute
//!   paths unless the server runs set-uid. Run as root, Xorg would take a virtual terminal, so
//!   it is started with `-novtswitch -sharevts -keeptty`.
//!
//! Both servers are started with `-displayfd 1`: the server picks a free display number itself
//! and writes it to its standard output (a pipe we read), which avoids races between parallel
//! tests. Its standard error, and Xorg's log, go to files in a private temporary folder that is
//! removed on drop. A server counts as started once it has written its display number and its
//! Unix socket `/tmp/.X11-unix/X<n>` accepts a connection.
//!
//! Display tests follow one policy, [`start_or_skip`]: when a server can't start (not
//! installed, a sandbox without `/tmp/.X11-unix`), the test prints `skipped: <reason>` and
//! passes, unless the environment variable [`REQUIRE_DISPLAY_ENV`] is `1` (CI sets it), in
//! which case the reason is an error and the test fails.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::os::unix::fs::DirBuilderExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use thiserror::Error;

/// The environment variable that turns a display test's skip into a failure (`1` = required).
pub const REQUIRE_DISPLAY_ENV: &str = "SKINRIG_REQUIRE_DISPLAY";

/// How long a server may take to report its display number and accept a connection.
const START_TIMEOUT: Duration = Duration::from_secs(20);

/// The dummy driver's outputs are `DUMMY0`..`DUMMY15`.
const MAX_DUMMY_MONITORS: usize = 16;

/// Why an X server could not be started.
#[derive(Debug, Error)]
pub enum XServerError {
    /// The server program is not on `PATH`.
    #[error("{program} is not installed (not found on PATH); install Debian package `{package}`")]
    NotInstalled { program: String, package: String },
    /// A screen or monitor size outside what X11 can address.
    #[error("{what}: {width}x{height} is not a valid screen size (1..=32767 each)")]
    InvalidSize {
        what: String,
        width: u32,
        height: u32,
    },
    /// No monitors, or more than the dummy driver's 16 outputs.
    #[error("dummy_xorg: {count} monitors asked; 1..={MAX_DUMMY_MONITORS} are supported")]
    MonitorCount { count: usize },
    /// The process could not be spawned.
    #[error("{program}: could not start: {source}")]
    Spawn {
        program: String,
        #[source]
        source: std::io::Error,
    },
    /// A file or folder of the server could not be written.
    #[error("{what} ({path}): {source}")]
    Io {
        what: String,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The server died during start-up; `tail` is the end of its log.
    #[error("{program} exited before it was ready ({status}); its log ({log}) ends with:\n{tail}")]
    Exited {
        program: String,
        status: String,
        log: PathBuf,
        tail: String,
    },
    /// The server did not become ready in time; `tail` is the end of its log.
    #[error("{program} was not ready after {waited_ms:.0} ms ({what}); its log ({log}) ends with:\n{tail}")]
    NotReady {
        program: String,
        what: String,
        waited_ms: f64,
        log: PathBuf,
        tail: String,
    },
}

/// One monitor of a server this module started, in root-window coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MonitorLayout {
    /// Left edge in the root window.
    pub x: i32,
    /// Top edge in the root window.
    pub y: i32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// A running private X server; dropping it kills the server and removes its folder.
#[derive(Debug)]
pub struct XServer {
    child: Child,
    program: String,
    display: String,
    screen_size: (u32, u32),
    monitors: Vec<MonitorLayout>,
    dir: PathBuf,
    log: PathBuf,
}

impl XServer {
    /// Starts `Xvfb` with one `width`×`height` 24-bit screen.
    pub fn xvfb(width: u32, height: u32) -> Result<Self, XServerError> {
        check_size("xvfb", width, height)?;
        let program = find_program("Xvfb", "xvfb")?;
        let dir = private_dir()?;
        let log = dir.join("Xvfb.stderr.log");
        let mut cmd = Command::new(&program);
        cmd.args([
            "-displayfd",
            "1",
            "-nolisten",
            "tcp",
            "-noreset",
            "-screen",
            "0",
        ])
        .arg(format!("{width}x{height}x24"));
        let monitors = vec![MonitorLayout {
            x: 0,
            y: 0,
            width,
            height,
        }];
        Self::launch(
            cmd,
            "Xvfb",
            dir,
            log.clone(),
            log,
            (width, height),
            monitors,
        )
    }

    /// Starts `Xorg` with the dummy video driver and one RandR output (CRTC) per entry of
    /// `monitors`, `(width, height)` each, placed left to right with their tops at y = 0.
    /// See the module documentation for the configuration it writes.
    pub fn dummy_xorg(monitors: &[(u32, u32)]) -> Result<Self, XServerError> {
        if monitors.is_empty() || monitors.len() > MAX_DUMMY_MONITORS {
            return Err(XServerError::MonitorCount {
                count: monitors.len(),
            });
        }
        for (i, &(w, h)) in monitors.iter().enumerate() {
            check_size(&format!("dummy_xorg monitor {i}"), w, h)?;
        }
        let mut layout = Vec::with_capacity(monitors.len());
        let mut x = 0u32;
        for &(width, height) in monitors {
            layout.push(MonitorLayout {
                x: i32::try_from(x).unwrap_or(i32::MAX),
                y: 0,
                width,
                height,
            });
            x = x.saturating_add(width);
        }
        let virtual_w = x;
        let virtual_h = monitors.iter().map(|m| m.1).max().unwrap_or(1);
        check_size("dummy_xorg bounding box", virtual_w, virtual_h)?;

        let program = find_program("Xorg", "xserver-xorg-core")?;
        let dir = private_dir()?;
        let conf = dir.join("xorg.conf");
        let conf_d = dir.join("xorg.conf.d");
        let log = dir.join("Xorg.log");
        let stderr_log = dir.join("Xorg.stderr.log");
        write_file(&conf, &dummy_xorg_conf(&layout, virtual_w, virtual_h))?;
        create_dir(&conf_d)?;
        // An empty -configdir is rejected ("Unable to locate/open config directory").
        write_file(
            &conf_d.join("00-skinrig.conf"),
            "# skinrig private server: everything is in ../xorg.conf\n",
        )?;
        let mut cmd = Command::new(&program);
        cmd.args(["-displayfd", "1", "-nolisten", "tcp", "-noreset"])
            .args(["-novtswitch", "-sharevts", "-keeptty"])
            .arg("-config")
            .arg(&conf)
            .arg("-configdir")
            .arg(&conf_d)
            .arg("-logfile")
            .arg(&log);
        Self::launch(
            cmd,
            "Xorg",
            dir,
            log,
            stderr_log,
            (virtual_w, virtual_h),
            layout,
        )
    }

    fn launch(
        mut cmd: Command,
        program: &str,
        dir: PathBuf,
        log: PathBuf,
        stderr_log: PathBuf,
        screen_size: (u32, u32),
        monitors: Vec<MonitorLayout>,
    ) -> Result<Self, XServerError> {
        let stderr = match File::create(&stderr_log) {
            Ok(f) => f,
            Err(source) => {
                remove_dir(&dir);
                return Err(XServerError::Io {
                    what: format!("{program} stderr log"),
                    path: stderr_log,
                    source,
                });
            }
        };
        let spawned = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr))
            .spawn();
        let child = match spawned {
            Ok(c) => c,
            Err(source) => {
                remove_dir(&dir);
                return Err(XServerError::Spawn {
                    program: program.into(),
                    source,
                });
            }
        };
        // From here on the server value owns the child: any early return drops it, which kills
        // the process and removes the folder.
        let mut server = XServer {
            child,
            program: program.into(),
            display: String::new(),
            screen_size,
            monitors,
            dir,
            log,
        };
        let number = server.wait_display_number()?;
        server.display = format!(":{number}");
        server.wait_socket(number)?;
        Ok(server)
    }

    /// Reads the number the server writes to `-displayfd` (its stdout) once it is listening.
    fn wait_display_number(&mut self) -> Result<u32, XServerError> {
        let Some(stdout) = self.child.stdout.take() else {
            return Err(self.not_ready("no pipe on its standard output", Duration::ZERO));
        };
        let (tx, rx) = mpsc::channel();
        // A thread because std has no read with a timeout; it keeps draining the pipe until
        // the server exits so the server never writes into a closed pipe.
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stdout);
            let mut line = String::new();
            let read = reader.read_line(&mut line).map(|_| line);
            let _ = tx.send(read);
            let _ = std::io::copy(&mut reader, &mut std::io::sink());
        });
        let start = Instant::now();
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Ok(line)) => {
                    return match line.trim().parse::<u32>() {
                        Ok(n) => Ok(n),
                        Err(_) => Err(self.exited_or_not_ready(
                            &format!("it wrote {:?} instead of a display number", line.trim()),
                            start.elapsed(),
                        )),
                    };
                }
                Ok(Err(e)) => {
                    return Err(self.exited_or_not_ready(
                        &format!("reading its display number failed: {e}"),
                        start.elapsed(),
                    ))
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(
                        self.exited_or_not_ready("its stdout reader stopped", start.elapsed())
                    )
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if let Ok(Some(_)) = self.child.try_wait() {
                        return Err(self.exited_or_not_ready("", start.elapsed()));
                    }
                    if start.elapsed() > START_TIMEOUT {
                        return Err(self.not_ready("no display number written", start.elapsed()));
                    }
                }
            }
        }
    }

    /// Waits until the display's Unix socket accepts a connection.
    fn wait_socket(&mut self, number: u32) -> Result<(), XServerError> {
        let path = PathBuf::from(format!("/tmp/.X11-unix/X{number}"));
        let start = Instant::now();
        loop {
            if UnixStream::connect(&path).is_ok() {
                return Ok(());
            }
            if let Ok(Some(_)) = self.child.try_wait() {
                return Err(self.exited_or_not_ready("", start.elapsed()));
            }
            if start.elapsed() > START_TIMEOUT {
                return Err(self.not_ready(
                    &format!("{} does not accept connections", path.display()),
                    start.elapsed(),
                ));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn exited_or_not_ready(&mut self, what: &str, waited: Duration) -> XServerError {
        // Give a dying server a moment, so the error says "exited" with its status and log.
        let deadline = Instant::now() + Duration::from_millis(500);
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return XServerError::Exited {
                    program: self.program.clone(),
                    status: status.to_string(),
                    log: self.log.clone(),
                    tail: self.log_tail(),
                };
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.not_ready(what, waited)
    }

    fn not_ready(&self, what: &str, waited: Duration) -> XServerError {
        XServerError::NotReady {
            program: self.program.clone(),
            what: what.into(),
            waited_ms: waited.as_secs_f64() * 1e3,
            log: self.log.clone(),
            tail: self.log_tail(),
        }
    }

    /// The last lines of the server's log and stderr, for error messages.
    fn log_tail(&self) -> String {
        let mut paths = vec![self.log.clone()];
        let stderr_log = self.dir.join(format!("{}.stderr.log", self.program));
        if stderr_log != self.log {
            paths.push(stderr_log);
        }
        let mut out = String::new();
        for p in paths {
            let mut text = String::new();
            if File::open(&p)
                .and_then(|mut f| f.read_to_string(&mut text))
                .is_ok()
            {
                let lines: Vec<&str> = text.lines().collect();
                let from = lines.len().saturating_sub(12);
                for l in &lines[from..] {
                    out.push_str("  ");
                    out.push_str(l);
                    out.push('\n');
                }
            }
        }
        out
    }

    /// The display name to connect to, e.g. `":3"`.
    pub fn display(&self) -> &str {
        &self.display
    }

    /// The root window's size in pixels (the bounding box of all monitors).
    pub fn screen_size(&self) -> (u32, u32) {
        self.screen_size
    }

    /// The monitors this server was configured with, left to right.
    pub fn monitors(&self) -> &[MonitorLayout] {
        &self.monitors
    }

    /// The server's log file (Xorg's `-logfile`, or Xvfb's standard error). It is removed with
    /// the server; copy it first when a test needs it.
    pub fn log_path(&self) -> &Path {
        &self.log
    }

    /// A command for a client of this server: `DISPLAY` set, `XAUTHORITY` removed (the server
    /// has no authorisation file and admits local clients).
    pub fn client_command(&self, program: &str) -> Command {
        let mut cmd = Command::new(program);
        cmd.env("DISPLAY", &self.display).env_remove("XAUTHORITY");
        cmd
    }
}

impl Drop for XServer {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SIGTERM first so the server removes its lock file and socket; SIGKILL if it
            // hangs. The pid is still ours: the child has not been reaped.
            if let Ok(pid) = libc::pid_t::try_from(self.child.id()) {
                // SAFETY: kill(2) with a pid we own and a valid signal has no memory effects.
                unsafe {
                    libc::kill(pid, libc::SIGTERM);
                }
            }
            let deadline = Instant::now() + Duration::from_secs(3);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = self.child.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if let Ok(None) = self.child.try_wait() {
                let _ = self.child.kill();
                let _ = self.child.wait();
            }
        }
        remove_dir(&self.dir);
    }
}

/// Whether display tests must fail instead of skipping (env [`REQUIRE_DISPLAY_ENV`] = `1`).
pub fn display_required() -> bool {
    std::env::var(REQUIRE_DISPLAY_ENV).is_ok_and(|v| v.trim() == "1")
}

/// The display-test policy in one call. `Ok(Some(server))`: run the test. `Ok(None)`: the
/// server could not start and a display is not required, so the reason has been printed as
/// `skipped: <reason>` and the test should return. `Err`: a display is required
/// ([`REQUIRE_DISPLAY_ENV`] = `1`) and the server could not start; the test fails with it.
///
/// ```no_run
/// use skinrig::rig::xserver::{start_or_skip, XServer};
/// let Some(x) = start_or_skip(XServer::xvfb(640, 480)).unwrap() else { return };
/// println!("testing on {}", x.display());
/// ```
pub fn start_or_skip<T>(started: Result<T, XServerError>) -> Result<Option<T>, XServerError> {
    match started {
        Ok(s) => Ok(Some(s)),
        Err(e) if display_required() => Err(e),
        Err(e) => {
            eprintln!("skipped: {e} (set {REQUIRE_DISPLAY_ENV}=1 to make this a failure)");
            Ok(None)
        }
    }
}

fn check_size(what: &str, width: u32, height: u32) -> Result<(), XServerError> {
    // X11 coordinates and sizes are 16-bit on the wire; RandR caps screens at 32767.
    if width == 0 || height == 0 || width > 32767 || height > 32767 {
        return Err(XServerError::InvalidSize {
            what: what.into(),
            width,
            height,
        });
    }
    Ok(())
}

/// The program's path on PATH, or why not.
fn find_program(name: &str, package: &str) -> Result<PathBuf, XServerError> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
        .ok_or_else(|| XServerError::NotInstalled {
            program: name.into(),
            package: package.into(),
        })
}

/// A fresh 0700 folder under the system temp dir.
fn private_dir() -> Result<PathBuf, XServerError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let base = std::env::temp_dir();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let mut last_err = None;
    for _ in 0..16 {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = base.join(format!("skinrig-x-{}-{n}-{nanos}", std::process::id()));
        match std::fs::DirBuilder::new().mode(0o700).create(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last_err = Some(e),
            Err(source) => {
                return Err(XServerError::Io {
                    what: "creating the X server's folder".into(),
                    path: dir,
                    source,
                })
            }
        }
    }
    Err(XServerError::Io {
        what: "creating the X server's folder".into(),
        path: base,
        source: last_err.unwrap_or_else(|| std::io::Error::other("no free name")),
    })
}

fn create_dir(path: &Path) -> Result<(), XServerError> {
    std::fs::create_dir(path).map_err(|source| XServerError::Io {
        what: "creating a folder".into(),
        path: path.to_path_buf(),
        source,
    })
}

fn write_file(path: &Path, text: &str) -> Result<(), XServerError> {
    std::fs::write(path, text).map_err(|source| XServerError::Io {
        what: "writing a file".into(),
        path: path.to_path_buf(),
        source,
    })
}

fn remove_dir(dir: &Path) {
    if !dir.as_os_str().is_empty() {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// A 60 Hz modeline for `width`×`height` with short blanking (like CVT reduced blanking), in
/// xorg.conf syntax: `"name" clock_mhz hdisp hsyncstart hsyncend htotal vdisp ... vtotal`.
fn modeline(name: &str, width: u32, height: u32) -> String {
    let (hs, he, ht) = (width + 48, width + 80, width + 160);
    let (vs, ve, vt) = (height + 3, height + 8, height + 30);
    let clock_mhz = f64::from(ht) * f64::from(vt) * 60.0 / 1e6;
    format!(
        "\"{name}\" {clock_mhz:.3} {width} {hs} {he} {ht} {height} {vs} {ve} {vt} +HSync -VSync"
    )
}

/// The xorg.conf for [`XServer::dummy_xorg`]: one Monitor section per dummy output, each with
/// its own mode, position and `Enable`.
fn dummy_xorg_conf(layout: &[MonitorLayout], virtual_w: u32, virtual_h: u32) -> String {
    // VideoRam is in KiB; the framebuffer is 4 bytes a pixel of the virtual screen, plus room.
    let video_ram_kib = (u64::from(virtual_w) * u64::from(virtual_h) * 4).div_ceil(1024) + 4096;
    // The dummy driver drops modes above its maximum dot clock (300 MHz unless DacSpeed says
    // otherwise) from the screen's mode list ("bad mode clock" in the log); 4K at 60 Hz with
    // these timings needs 526 MHz.
    let max_clock_mhz = layout
        .iter()
        .map(|m| f64::from(m.width + 160) * f64::from(m.height + 30) * 60.0 / 1e6)
        .fold(300.0_f64, f64::max)
        .ceil()
        + 1.0;
    let mut s = String::new();
    s.push_str(
        "# Written by skinrig::rig::xserver::XServer::dummy_xorg.\n\
         Section \"ServerFlags\"\n\
         \x20 Option \"AutoAddDevices\" \"false\"\n\
         \x20 Option \"AutoEnableDevices\" \"false\"\n\
         \x20 Option \"DontVTSwitch\" \"true\"\n\
         EndSection\n\n",
    );
    s.push_str("Section \"Device\"\n  Identifier \"skinrig-dummy\"\n  Driver \"dummy\"\n");
    s.push_str(&format!(
        "  VideoRam {video_ram_kib}\n  DacSpeed {max_clock_mhz:.0}\n"
    ));
    for i in 0..layout.len() {
        s.push_str(&format!(
            "  Option \"Monitor-DUMMY{i}\" \"skinrig-mon{i}\"\n"
        ));
    }
    s.push_str("EndSection\n\n");
    for (i, m) in layout.iter().enumerate() {
        let mode = format!("skinrig_{}x{}", m.width, m.height);
        s.push_str(&format!(
            "Section \"Monitor\"\n  Identifier \"skinrig-mon{i}\"\n  \
             HorizSync 1.0-2000.0\n  VertRefresh 1.0-500.0\n  Modeline {}\n  \
             Option \"PreferredMode\" \"{mode}\"\n  Option \"Position\" \"{} {}\"\n  \
             Option \"Enable\" \"true\"\n",
            modeline(&mode, m.width, m.height),
            m.x,
            m.y
        ));
        if i == 0 {
            s.push_str("  Option \"Primary\" \"true\"\n");
        }
        s.push_str("EndSection\n\n");
    }
    s.push_str(&format!(
        "Section \"Screen\"\n  Identifier \"skinrig-screen\"\n  Device \"skinrig-dummy\"\n  \
         Monitor \"skinrig-mon0\"\n  DefaultDepth 24\n  SubSection \"Display\"\n    \
         Depth 24\n    Virtual {virtual_w} {virtual_h}\n  EndSubSection\nEndSection\n"
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dummy_conf_has_one_enabled_monitor_per_output() {
        let layout = [
            MonitorLayout {
                x: 0,
                y: 0,
                width: 1280,
                height: 720,
            },
            MonitorLayout {
                x: 1280,
                y: 0,
                width: 800,
                height: 600,
            },
        ];
        let conf = dummy_xorg_conf(&layout, 2080, 720);
        assert!(conf.contains("Option \"Monitor-DUMMY0\" \"skinrig-mon0\""));
        assert!(conf.contains("Option \"Monitor-DUMMY1\" \"skinrig-mon1\""));
        assert!(!conf.contains("DUMMY2"));
        assert!(conf.contains("Option \"Position\" \"1280 0\""));
        assert!(conf.contains("Option \"PreferredMode\" \"skinrig_800x600\""));
        assert!(conf.contains("Virtual 2080 720"));
        // The values docs/rig.md shows.
        assert!(conf.contains("VideoRam 9946\n  DacSpeed 301\n"), "{conf}");
        assert!(conf.contains(
            "Modeline \"skinrig_800x600\" 36.288 800 848 880 960 600 603 608 630 +HSync -VSync"
        ));
        assert!(conf.contains(
            "Modeline \"skinrig_1280x720\" 64.800 1280 1328 1360 1440 720 723 728 750 +HSync"
        ));
        assert_eq!(conf.matches("Option \"Enable\" \"true\"").count(), 2);
        assert_eq!(conf.matches("Option \"Primary\"").count(), 1);
    }

    #[test]
    fn modeline_timings_are_ordered() {
        let m = modeline("m", 1920, 1080);
        let nums: Vec<f64> = m
            .split_whitespace()
            .skip(1)
            .take(9)
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(nums[1], 1920.0);
        assert!(nums[1] < nums[2] && nums[2] < nums[3] && nums[3] < nums[4]);
        assert!(nums[5] < nums[6] && nums[6] < nums[7] && nums[7] < nums[8]);
        // 60 Hz: clock = htotal * vtotal * 60.
        assert!((nums[0] * 1e6 / (nums[4] * nums[8]) - 60.0).abs() < 0.01);
    }

    #[test]
    fn bad_sizes_and_counts_are_refused_before_anything_starts() {
        assert!(matches!(
            XServer::xvfb(0, 480),
            Err(XServerError::InvalidSize { width: 0, .. })
        ));
        assert!(matches!(
            XServer::dummy_xorg(&[]),
            Err(XServerError::MonitorCount { count: 0 })
        ));
        assert!(matches!(
            XServer::dummy_xorg(&[(640, 480); 17]),
            Err(XServerError::MonitorCount { count: 17 })
        ));
        assert!(matches!(
            XServer::dummy_xorg(&[(20000, 480), (20000, 480)]),
            Err(XServerError::InvalidSize { .. })
        ));
    }

    /// Starts Xvfb, connects through its socket, and checks that drop removes the server.
    #[test]
    fn xvfb_starts_accepts_clients_and_stops_on_drop() {
        let Some(x) = start_or_skip(XServer::xvfb(320, 200)).unwrap() else {
            return;
        };
        let number: u32 = x.display().trim_start_matches(':').parse().unwrap();
        let socket = PathBuf::from(format!("/tmp/.X11-unix/X{number}"));
        assert!(UnixStream::connect(&socket).is_ok());
        let dir = x.dir.clone();
        assert!(dir.is_dir());
        drop(x);
        assert!(UnixStream::connect(&socket).is_err());
        assert!(!dir.exists());
    }

    /// Two dummy monitors, as a RandR client (`xrandr --listmonitors`) sees them.
    #[test]
    fn dummy_xorg_lists_two_monitors_side_by_side() {
        let Some(x) = start_or_skip(XServer::dummy_xorg(&[(1280, 720), (800, 600)])).unwrap()
        else {
            return;
        };
        assert_eq!(x.screen_size(), (2080, 720));
        let out = match x.client_command("xrandr").arg("--listmonitors").output() {
            Ok(o) => o,
            Err(e) if !display_required() => {
                eprintln!("skipped: xrandr could not run: {e}");
                return;
            }
            Err(e) => panic!("xrandr could not run: {e}"),
        };
        assert!(out.status.success(), "{out:?}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.starts_with("Monitors: 2"), "{text}");
        // e.g. " 1: +DUMMY1 800/212x600/159+1280+0  DUMMY1"
        let geometry = |line: &str| -> Option<String> {
            let g = line.split_whitespace().nth(2)?;
            let (w, rest) = g.split_once('/')?;
            let (_, rest) = rest.split_once('x')?;
            let (h, pos) = rest.split_once('/')?;
            let pos = &pos[pos.find('+')?..];
            Some(format!("{w}x{h}{pos}"))
        };
        let monitors: Vec<String> = text.lines().skip(1).filter_map(geometry).collect();
        assert_eq!(monitors, ["1280x720+0+0", "800x600+1280+0"], "{text}");
    }
}
