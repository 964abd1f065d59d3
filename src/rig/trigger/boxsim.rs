//! A simulated skinrig-trigger box on a pseudo-terminal, for tests and for
//! `skinrig trigger simulate` (Linux).
//!
//! [`BoxSim::start`] creates a PTY pair and answers the protocol of docs/trigger.md on its
//! master end, in a thread, as the reference firmware does; a controller opens
//! [`BoxSim::path`] (the slave end) like any serial port. It models what real boxes do wrong
//! when [`BoxSimConfig`] asks: resetting after N pulses, never answering, noise on the line,
//! slow replies. Opening the port models an Arduino's DTR reset: the box restarts and sends
//! `READY` (unless `ready_on_open` is off). `on_pulse` is called at each pulse's leading edge,
//! before its `OK` goes out, so a simulated camera can be triggered from it. Dropping the
//! [`BoxSim`] stops the thread and closes the master: a controller still holding the port
//! then sees it disconnect.
//!
//! ```no_run
//! use skinrig::rig::trigger::boxsim::{BoxSim, BoxSimConfig};
//! let sim = BoxSim::start(BoxSimConfig { reset_after: Some(17), ..BoxSimConfig::default() })?;
//! println!("a trigger box on {}", sim.path());
//! # Ok::<(), skinrig::rig::DeviceError>(())
//! ```
#![cfg(target_os = "linux")]

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use super::serial::{
    BOX_MAX_LINE_BYTES, MAX_DELAY_US, MAX_PULSE_WIDTH_US, MAX_TRAIN_DURATION_US, MAX_TRAIN_PULSES,
    PROTOCOL_ID, PROTOCOL_VERSION, SYNC_TIMEOUT_MS,
};
use crate::rig::DeviceError;

/// Noise the simulated box puts on the line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Garbage {
    /// A clean line.
    #[default]
    None,
    /// Before every reply: a line of binary bytes, a line of text, an over-long line, a
    /// malformed `OK` and an empty line; then the reply itself.
    Interleaved,
    /// From the first `PULSE` or `TRAIN` on, lines of noise without end instead of any reply.
    Endless,
    /// From the first `PULSE` or `TRAIN` on, noise with no newline at all.
    EndlessLine,
}

/// Called with the box's counter at each pulse's leading edge.
pub type PulseCallback = Box<dyn FnMut(u64) + Send>;

/// How the simulated box behaves.
pub struct BoxSimConfig {
    /// The version it reports (`READY skinrig-trigger <version> <detail>`).
    pub version: String,
    /// Free text after the version.
    pub detail: String,
    /// Opening the port resets the box (an Arduino's DTR reset): counter to 0, then `READY`
    /// after `boot_delay`. Off: a box that keeps running across opens and says nothing until
    /// asked.
    pub ready_on_open: bool,
    /// From a reset to its `READY` (a bootloader's wait); input in between is lost.
    pub boot_delay: Duration,
    /// After every N acknowledged pulses the box resets (counter back to 0).
    pub reset_after: Option<u64>,
    /// Whether such a reset is announced with `READY` (a box whose `READY` was lost: off).
    pub announce_reset: bool,
    /// Never writes anything (a broken TX wire); commands are still carried out. Can be
    /// changed while running ([`BoxSim::set_silent`]).
    pub silent: bool,
    pub garbage: Garbage,
    /// Added before every `OK` (a box slow to acknowledge its pulses).
    pub reply_delay: Duration,
    /// The sync input's edges (`SYNC 1`), one every period from the start; `None`: nothing is
    /// wired to it and synced pulses end in `ERR sync timeout`.
    pub sync_period: Option<Duration>,
    pub on_pulse: Option<PulseCallback>,
}

impl Default for BoxSimConfig {
    fn default() -> Self {
        Self {
            version: PROTOCOL_VERSION.into(),
            detail: "boxsim".into(),
            ready_on_open: true,
            boot_delay: Duration::ZERO,
            reset_after: None,
            announce_reset: true,
            silent: false,
            garbage: Garbage::None,
            reply_delay: Duration::ZERO,
            sync_period: None,
            on_pulse: None,
        }
    }
}

impl std::fmt::Debug for BoxSimConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BoxSimConfig")
            .field("version", &self.version)
            .field("detail", &self.detail)
            .field("ready_on_open", &self.ready_on_open)
            .field("boot_delay", &self.boot_delay)
            .field("reset_after", &self.reset_after)
            .field("announce_reset", &self.announce_reset)
            .field("silent", &self.silent)
            .field("garbage", &self.garbage)
            .field("reply_delay", &self.reply_delay)
            .field("sync_period", &self.sync_period)
            .field("on_pulse", &self.on_pulse.is_some())
            .finish()
    }
}

/// Counters the simulator keeps, readable while it runs.
#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    silent: AtomicBool,
    pulses: AtomicU64,
    resets: AtomicU64,
    opens: AtomicU64,
    commands: AtomicU64,
}

/// A running simulated box. Dropping it stops it.
pub struct BoxSim {
    path: String,
    shared: Arc<Shared>,
    wake: UnixStream,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for BoxSim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BoxSim").field("path", &self.path).finish()
    }
}

/// `TTYPort::pair` is not safe to call from several threads at once.
static PAIR_LOCK: Mutex<()> = Mutex::new(());

fn sim_error(reason: impl Into<String>) -> DeviceError {
    DeviceError::failed("simulated trigger box", reason)
}

fn os_error(what: &str) -> DeviceError {
    sim_error(format!("{what}: {}", std::io::Error::last_os_error()))
}

impl BoxSim {
    /// Creates the PTY pair and starts the box on it.
    pub fn start(mut config: BoxSimConfig) -> Result<Self, DeviceError> {
        let (master, slave) = {
            let _guard = PAIR_LOCK.lock().unwrap_or_else(|e| e.into_inner());
            TTYPort::pair().map_err(|e| sim_error(format!("cannot create a PTY pair: {e}")))?
        };
        let path = slave
            .name()
            .ok_or_else(|| sim_error("the PTY's slave end has no path"))?;
        let inotify = watch_opens(&path)?;
        // The box learns that a controller opened or closed the port from these events; the
        // slave end held here is closed only now that the watch is in place, so no open can
        // be missed (its own close is the first event).
        drop(slave);
        let master_fd = master.as_raw_fd();
        // SAFETY: fcntl on a descriptor this function owns (through `master`).
        let rc = unsafe { libc::fcntl(master_fd, libc::F_SETFL, libc::O_NONBLOCK) };
        if rc < 0 {
            return Err(os_error("cannot make the PTY master non-blocking"));
        }
        let (wake, wake_rx) = UnixStream::pair()
            .map_err(|e| sim_error(format!("cannot create the wake-up socket: {e}")))?;
        wake_rx
            .set_nonblocking(true)
            .map_err(|e| sim_error(format!("cannot set up the wake-up socket: {e}")))?;
        let shared = Arc::new(Shared::default());
        shared.silent.store(config.silent, Ordering::SeqCst);
        let on_pulse = config.on_pulse.take();
        let now = Instant::now();
        let mut sim = Sim {
            config,
            on_pulse,
            _master: master,
            master_fd,
            inotify,
            wake_rx,
            shared: shared.clone(),
            // The slave end held above counts as one open until its close event is read.
            open_files: 1,
            listening: true,
            rx: Vec::new(),
            rx_overflow: false,
            lines: VecDeque::new(),
            tx: VecDeque::new(),
            actions: VecDeque::new(),
            booting_until: None,
            count: 0,
            delay_us: 0,
            sync: false,
            flooding: false,
            started: now,
        };
        let thread = std::thread::Builder::new()
            .name("boxsim".into())
            .spawn(move || sim.run())
            .map_err(|e| sim_error(format!("cannot start the simulator thread: {e}")))?;
        tracing::debug!(%path, "simulated trigger box started");
        Ok(Self {
            path,
            shared,
            wake,
            thread: Some(thread),
        })
    }

    /// The port to open (`/dev/pts/N`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Pulses sent since the simulator started (across resets).
    pub fn pulses(&self) -> u64 {
        self.shared.pulses.load(Ordering::SeqCst)
    }

    /// Resets after `reset_after` pulses so far (not the resets by opening the port).
    pub fn resets(&self) -> u64 {
        self.shared.resets.load(Ordering::SeqCst)
    }

    /// How many times a controller opened the port (first opens only: while the port is open,
    /// another program's attempt is not counted).
    pub fn opens(&self) -> u64 {
        self.shared.opens.load(Ordering::SeqCst)
    }

    /// Command lines received.
    pub fn commands(&self) -> u64 {
        self.shared.commands.load(Ordering::SeqCst)
    }

    /// Stops (or resumes) answering: a box whose replies stop coming mid-session.
    pub fn set_silent(&self, silent: bool) {
        self.shared.silent.store(silent, Ordering::SeqCst);
    }
}

impl Drop for BoxSim {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // A failed write only means the thread has already gone.
        let _ = self.wake.write_all(b"x");
        if let Some(t) = self.thread.take() {
            if t.join().is_err() {
                tracing::error!(path = %self.path, "the simulated trigger box's thread panicked");
            }
        }
    }
}

/// An inotify descriptor that reports opens and closes of `path`.
fn watch_opens(path: &str) -> Result<OwnedFd, DeviceError> {
    let c_path = std::ffi::CString::new(path)
        .map_err(|_| sim_error(format!("PTY path {path:?} has a NUL byte")))?;
    // SAFETY: plain syscalls; the descriptor is owned by the OwnedFd right after.
    let fd = unsafe { libc::inotify_init1(libc::IN_NONBLOCK | libc::IN_CLOEXEC) };
    if fd < 0 {
        return Err(os_error("inotify_init1"));
    }
    // SAFETY: `fd` was just returned by inotify_init1 and is owned by nobody else.
    let fd = unsafe { OwnedFd::from_raw_fd(fd) };
    // SAFETY: `c_path` is a valid NUL-terminated string that outlives the call.
    let wd = unsafe {
        libc::inotify_add_watch(
            fd.as_raw_fd(),
            c_path.as_ptr(),
            libc::IN_OPEN | libc::IN_CLOSE_WRITE | libc::IN_CLOSE_NOWRITE,
        )
    };
    if wd < 0 {
        return Err(os_error(&format!("cannot watch {path} for opens")));
    }
    Ok(fd)
}

/// Something the box does at a given time.
#[derive(Debug)]
enum Action {
    /// A pulse's leading edge.
    Edge,
    /// `OK <counter>`, then the reset `reset_after` asks for, if it is due.
    Ok,
    Reply(String),
}

struct Sim {
    config: BoxSimConfig,
    on_pulse: Option<PulseCallback>,
    /// Owns the master descriptor: dropping it hangs up the controller's end.
    _master: TTYPort,
    master_fd: RawFd,
    inotify: OwnedFd,
    wake_rx: UnixStream,
    shared: Arc<Shared>,
    /// Open files on the slave end, from the inotify events.
    open_files: i64,
    /// Whether the master is polled. A master whose slave end nobody has open reports a
    /// hang-up without end, so it is left out of the poll until the next open.
    listening: bool,
    /// The line being received.
    rx: Vec<u8>,
    /// It is too long: dropped up to its newline, then answered `ERR line too long`.
    rx_overflow: bool,
    /// Received lines not yet handled (`None`: one that was too long).
    lines: VecDeque<Option<Vec<u8>>>,
    tx: VecDeque<u8>,
    /// Busy while not empty: the next command is read only when everything it started is done
    /// (the reference firmware handles one command at a time, too).
    actions: VecDeque<(Instant, Action)>,
    booting_until: Option<Instant>,
    count: u64,
    delay_us: u32,
    sync: bool,
    flooding: bool,
    started: Instant,
}

/// Lines a box holds before it drops input (the reference firmware holds one).
const MAX_QUEUED_LINES: usize = 64;

const INTERLEAVED: &[&[u8]] = &[
    b"\x00\xff\xfe\x80\x1b[2J noise\r\n",
    b"bootloader v2 says hello\r\n",
    b"OK\r\n",
    b"\r\n",
];

impl Sim {
    fn connected(&self) -> bool {
        self.open_files > 0
    }

    fn silent(&self) -> bool {
        self.shared.silent.load(Ordering::SeqCst)
    }

    fn run(&mut self) {
        while !self.shared.stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            self.run_due(now);
            if self.booting_until.is_some_and(|t| t <= now) {
                self.booting_until = None;
                self.emit(&format!(
                    "READY {PROTOCOL_ID} {} {}",
                    self.config.version, self.config.detail
                ));
            }
            if self.actions.is_empty() && self.booting_until.is_none() {
                self.handle_lines(now);
            }
            self.top_up_flood();
            if let Err(e) = self.wait(now) {
                tracing::error!("simulated trigger box stops: {e}");
                return;
            }
        }
    }

    fn run_due(&mut self, now: Instant) {
        while self.actions.front().is_some_and(|(t, _)| *t <= now) {
            let Some((_, action)) = self.actions.pop_front() else {
                break;
            };
            match action {
                Action::Edge => {
                    self.count += 1;
                    self.shared.pulses.fetch_add(1, Ordering::SeqCst);
                    if let Some(f) = self.on_pulse.as_mut() {
                        f(self.count);
                    }
                }
                Action::Ok => {
                    self.emit(&format!("OK {}", self.count));
                    if self.config.reset_after.is_some_and(|n| self.count >= n) {
                        self.reset(self.config.announce_reset, now);
                        self.shared.resets.fetch_add(1, Ordering::SeqCst);
                    }
                }
                Action::Reply(line) => self.emit(&line),
            }
        }
    }

    /// The box restarts: counter, delay and sync back to their power-on values, pending input
    /// and output lost.
    fn reset(&mut self, announce: bool, now: Instant) {
        tracing::debug!(count = self.count, "simulated trigger box resets");
        self.count = 0;
        self.delay_us = 0;
        self.sync = false;
        self.rx.clear();
        self.rx_overflow = false;
        self.lines.clear();
        self.actions.clear();
        self.flooding = false;
        self.booting_until = announce.then(|| now + self.config.boot_delay);
    }

    /// Queues a reply line (`\r\n`-terminated, as Arduino's `println` sends).
    fn emit(&mut self, line: &str) {
        if self.silent() || !self.connected() {
            return;
        }
        if self.config.garbage == Garbage::Interleaved {
            for g in INTERLEAVED {
                self.tx.extend(g.iter());
            }
            self.tx.extend(std::iter::repeat_n(b'Z', 300));
            self.tx.push_back(b'\n');
        }
        self.tx.extend(line.trim_end().as_bytes());
        self.tx.extend(b"\r\n");
    }

    fn top_up_flood(&mut self) {
        if !self.flooding || self.silent() || !self.connected() || self.tx.len() >= 2048 {
            return;
        }
        match self.config.garbage {
            Garbage::Endless => {
                for g in INTERLEAVED {
                    self.tx.extend(g.iter());
                }
            }
            Garbage::EndlessLine => self.tx.extend(std::iter::repeat_n(b'A', 1024)),
            Garbage::None | Garbage::Interleaved => {}
        }
    }

    fn handle_lines(&mut self, now: Instant) {
        while self.actions.is_empty() && self.booting_until.is_none() {
            let Some(line) = self.lines.pop_front() else {
                return;
            };
            let Some(mut line) = line else {
                self.later(now, Action::Reply("ERR line too long".into()));
                continue;
            };
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            if line.is_empty() {
                continue;
            }
            self.shared.commands.fetch_add(1, Ordering::SeqCst);
            if matches!(self.config.garbage, Garbage::Endless | Garbage::EndlessLine)
                && (line.starts_with(b"PULSE") || line.starts_with(b"TRAIN") || self.flooding)
            {
                self.flooding = true;
                continue;
            }
            let text = String::from_utf8_lossy(&line).into_owned();
            self.command(&text, now);
        }
    }

    fn later(&mut self, at: Instant, action: Action) {
        self.actions.push_back((at, action));
    }

    /// One command line, as docs/trigger.md specifies it.
    fn command(&mut self, line: &str, now: Instant) {
        let words: Vec<&str> = line.split([' ', '\t']).filter(|w| !w.is_empty()).collect();
        if words.is_empty() {
            // Blanks only: an empty line, which gets no reply.
            return;
        }
        let num = |s: &str| -> Option<u32> {
            if s.bytes().all(|b| b.is_ascii_digit()) {
                s.parse().ok()
            } else {
                None
            }
        };
        let reply = |s: String| Some(Action::Reply(s));
        let immediate = match words.as_slice() {
            ["ID?"] => reply(format!(
                "ID {PROTOCOL_ID} {} {}",
                self.config.version, self.config.detail
            )),
            ["COUNT?"] => reply(format!("COUNT {}", self.count)),
            ["DELAY?"] => reply(format!("DELAY {}", self.delay_us)),
            ["SYNC?"] => reply(format!("SYNC {}", u8::from(self.sync))),
            ["DELAY", us] => match num(us) {
                Some(us) if us <= MAX_DELAY_US => {
                    self.delay_us = us;
                    reply(format!("DELAY {us}"))
                }
                Some(_) => reply("ERR out of range".into()),
                None => reply("ERR bad argument".into()),
            },
            ["SYNC", "0"] | ["SYNC", "1"] => {
                self.sync = words[1] == "1";
                reply(format!("SYNC {}", words[1]))
            }
            ["PULSE", w] => match num(w) {
                Some(w) if (1..=MAX_PULSE_WIDTH_US).contains(&w) => {
                    self.pulses(now, 1, 0, w);
                    None
                }
                Some(_) => reply("ERR out of range".into()),
                None => reply("ERR bad argument".into()),
            },
            ["TRAIN", n, p, w] => match (num(n), num(p), num(w)) {
                (Some(n), Some(p), Some(w)) => {
                    if !(1..=MAX_TRAIN_PULSES).contains(&n)
                        || !(1..=MAX_PULSE_WIDTH_US).contains(&w)
                        || p <= w
                        || u64::from(n) * u64::from(p) > MAX_TRAIN_DURATION_US
                    {
                        reply("ERR out of range".into())
                    } else {
                        self.pulses(now, n, p, w);
                        None
                    }
                }
                _ => reply("ERR bad argument".into()),
            },
            ["ID?" | "COUNT?" | "DELAY?" | "SYNC?" | "DELAY" | "SYNC" | "PULSE" | "TRAIN", ..] => {
                reply("ERR bad argument".into())
            }
            _ => reply("ERR unknown command".into()),
        };
        if let Some(a) = immediate {
            self.later(now, a);
        }
    }

    /// Schedules `n` pulses of `width_us`, one every `period_us`, after the delay (and the sync
    /// edge), then `OK`.
    fn pulses(&mut self, now: Instant, n: u32, period_us: u32, width_us: u32) {
        let mut start = now;
        if self.sync {
            match self.config.sync_period {
                Some(p) if !p.is_zero() => {
                    let since = now.saturating_duration_since(self.started);
                    let k = since.as_nanos() / p.as_nanos() + 1;
                    let k = u32::try_from(k).unwrap_or(u32::MAX);
                    start = self.started + p.saturating_mul(k);
                }
                _ => {
                    let at = now + Duration::from_millis(u64::from(SYNC_TIMEOUT_MS));
                    self.later(at, Action::Reply("ERR sync timeout".into()));
                    return;
                }
            }
        }
        start += Duration::from_micros(u64::from(self.delay_us));
        let period = Duration::from_micros(u64::from(period_us));
        for i in 0..n {
            self.later(start + period * i, Action::Edge);
        }
        let end = start + period * (n - 1) + Duration::from_micros(u64::from(width_us));
        let at = end + self.config.reply_delay;
        self.later(at, Action::Ok);
    }

    /// Waits for input, room for output, an open or close of the port, a wake-up, or the next
    /// scheduled action.
    fn wait(&mut self, now: Instant) -> Result<(), String> {
        let next = self
            .actions
            .front()
            .map(|(t, _)| *t)
            .into_iter()
            .chain(self.booting_until)
            .min();
        let timeout = next.map(|t| t.saturating_duration_since(now));
        let poll_master = self.connected() && self.listening;
        let mut master_events = libc::POLLIN;
        if !self.tx.is_empty() {
            master_events |= libc::POLLOUT;
        }
        let mut fds = [
            libc::pollfd {
                fd: self.wake_rx.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: self.inotify.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: if poll_master { self.master_fd } else { -1 },
                events: master_events,
                revents: 0,
            },
        ];
        let ts = timeout.map(|d| libc::timespec {
            tv_sec: libc::time_t::try_from(d.as_secs()).unwrap_or(libc::time_t::MAX),
            // Below 10^9, so it fits in any c_long.
            tv_nsec: libc::c_long::from(i32::try_from(d.subsec_nanos()).unwrap_or(0)),
        });
        let ts_ptr = ts
            .as_ref()
            .map_or(std::ptr::null(), |t| t as *const libc::timespec);
        // SAFETY: `fds` is a valid array of 3 pollfds and `ts_ptr` null or a valid timespec,
        // both alive for the call.
        let rc = unsafe { libc::ppoll(fds.as_mut_ptr(), 3, ts_ptr, std::ptr::null()) };
        if rc < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                return Ok(());
            }
            return Err(format!("ppoll: {e}"));
        }
        if fds[0].revents != 0 {
            let mut buf = [0u8; 16];
            while matches!(self.wake_rx.read(&mut buf), Ok(n) if n > 0) {}
        }
        let opens_before = self.shared.opens.load(Ordering::SeqCst);
        if fds[1].revents != 0 {
            self.read_open_events(Instant::now())?;
        }
        let reopened = self.shared.opens.load(Ordering::SeqCst) != opens_before;
        let ev = fds[2].revents;
        // A hang-up seen by this poll predates an open read from inotify after it (the last
        // holder closed, then a controller opened the port again while this thread was not
        // running): the port is held now, so the hang-up is stale.
        let hung_up = ev & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0 && !reopened;
        if hung_up && ev & libc::POLLIN == 0 {
            // Nobody holds the port (the close event is on its way): listen again on the next
            // open.
            self.listening = false;
            self.tx.clear();
        } else {
            if ev & libc::POLLIN != 0 {
                self.read_master();
            }
            if ev & libc::POLLOUT != 0 {
                self.write_master();
            }
        }
        Ok(())
    }

    fn read_open_events(&mut self, now: Instant) -> Result<(), String> {
        let mut buf = [0u8; 4096];
        loop {
            // SAFETY: reading into a buffer of the given length from the owned inotify fd.
            let n = unsafe {
                libc::read(
                    self.inotify.as_raw_fd(),
                    buf.as_mut_ptr().cast::<libc::c_void>(),
                    buf.len(),
                )
            };
            if n < 0 {
                let e = std::io::Error::last_os_error();
                return match e.kind() {
                    std::io::ErrorKind::WouldBlock => Ok(()),
                    std::io::ErrorKind::Interrupted => continue,
                    _ => Err(format!("reading inotify events: {e}")),
                };
            }
            let n = usize::try_from(n).unwrap_or(0);
            if n == 0 {
                return Ok(());
            }
            // struct inotify_event: wd i32, mask u32, cookie u32, len u32, name[len].
            let mut off = 0;
            while off + 16 <= n {
                let word = |i: usize| {
                    let b = &buf[off + i..off + i + 4];
                    u32::from_ne_bytes([b[0], b[1], b[2], b[3]])
                };
                let mask = word(4);
                let len = usize::try_from(word(12)).unwrap_or(0);
                off += 16 + len;
                if mask & libc::IN_OPEN != 0 {
                    self.open_files += 1;
                    if self.open_files == 1 {
                        self.opened(now);
                    }
                }
                if mask & (libc::IN_CLOSE_WRITE | libc::IN_CLOSE_NOWRITE) != 0 {
                    self.open_files = (self.open_files - 1).max(0);
                    if self.open_files == 0 {
                        self.closed();
                    }
                }
            }
        }
    }

    /// A controller opened the port: DTR rises, and a box that resets on it restarts.
    fn opened(&mut self, now: Instant) {
        self.shared.opens.fetch_add(1, Ordering::SeqCst);
        self.listening = true;
        self.rx.clear();
        self.rx_overflow = false;
        self.lines.clear();
        self.tx.clear();
        if self.config.ready_on_open {
            self.reset(true, now);
        }
        tracing::debug!(ready = self.config.ready_on_open, "port opened");
    }

    /// The last holder closed the port: what was on its way is lost; a pulse under way still
    /// happens.
    fn closed(&mut self) {
        self.tx.clear();
        self.rx.clear();
        self.rx_overflow = false;
        self.lines.clear();
        self.flooding = false;
        self.actions.retain(|(_, a)| matches!(a, Action::Edge));
        tracing::debug!("port closed");
    }

    fn read_master(&mut self) {
        let mut buf = [0u8; 1024];
        loop {
            // SAFETY: reading into a buffer of the given length from the master fd, owned by
            // `self._master`.
            let n = unsafe {
                libc::read(
                    self.master_fd,
                    buf.as_mut_ptr().cast::<libc::c_void>(),
                    buf.len(),
                )
            };
            let Ok(n) = usize::try_from(n) else {
                // EAGAIN: all read; EIO: the other end closed (the inotify event follows).
                return;
            };
            if n == 0 {
                return;
            }
            if self.booting_until.is_some() {
                // A bootloader does not hand what it received to the sketch.
                continue;
            }
            for &b in &buf[..n] {
                if b == b'\n' {
                    let line = std::mem::take(&mut self.rx);
                    let line = if std::mem::take(&mut self.rx_overflow) {
                        None
                    } else {
                        Some(line)
                    };
                    // A real box's input buffer is small too: what does not fit is lost.
                    if self.lines.len() < MAX_QUEUED_LINES {
                        self.lines.push_back(line);
                    }
                } else if self.rx.len() + 1 >= BOX_MAX_LINE_BYTES {
                    self.rx.clear();
                    self.rx_overflow = true;
                } else if !self.rx_overflow {
                    self.rx.push(b);
                }
            }
        }
    }

    fn write_master(&mut self) {
        while !self.tx.is_empty() {
            let (a, _) = self.tx.as_slices();
            // SAFETY: writing from a valid slice to the master fd owned by `self._master`.
            let n =
                unsafe { libc::write(self.master_fd, a.as_ptr().cast::<libc::c_void>(), a.len()) };
            let Ok(n) = usize::try_from(n) else {
                return;
            };
            if n == 0 {
                return;
            }
            self.tx.drain(..n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_line(port: &mut dyn SerialPort, deadline: Instant) -> String {
        let mut line = Vec::new();
        let mut b = [0u8; 1];
        while Instant::now() < deadline {
            match port.read(&mut b) {
                Ok(1) if b[0] == b'\n' => break,
                Ok(1) => line.push(b[0]),
                _ => {}
            }
        }
        String::from_utf8_lossy(&line).trim_end().to_string()
    }

    #[test]
    fn answers_the_protocol_and_announces_opens() {
        let pulses = Arc::new(AtomicU64::new(0));
        let seen = pulses.clone();
        let sim = BoxSim::start(BoxSimConfig {
            on_pulse: Some(Box::new(move |n| seen.store(n, Ordering::SeqCst))),
            ..BoxSimConfig::default()
        })
        .expect("simulator starts");
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut port = serialport::new(sim.path(), 115_200)
            .timeout(Duration::from_millis(100))
            .open()
            .expect("opens the PTY");
        assert_eq!(
            read_line(port.as_mut(), deadline),
            "READY skinrig-trigger 1.0 boxsim"
        );
        for (cmd, want) in [
            ("ID?", "ID skinrig-trigger 1.0 boxsim"),
            ("COUNT?", "COUNT 0"),
            ("PULSE 10", "OK 1"),
            ("TRAIN 3 200 50", "OK 4"),
            ("TRAIN 3 50 50", "ERR out of range"),
            ("PULSE 0", "ERR out of range"),
            ("PULSE x", "ERR bad argument"),
            ("DELAY 20", "DELAY 20"),
            ("SYNC 1", "SYNC 1"),
            ("PULSE 10", "ERR sync timeout"),
            ("SYNC?", "SYNC 1"),
            ("HELLO", "ERR unknown command"),
            (&"X".repeat(100), "ERR line too long"),
            ("COUNT?", "COUNT 4"),
        ] {
            port.write_all(format!("{cmd}\n").as_bytes())
                .expect("writes");
            assert_eq!(read_line(port.as_mut(), deadline), want, "reply to {cmd}");
        }
        assert_eq!(pulses.load(Ordering::SeqCst), 4);
        assert_eq!(sim.pulses(), 4);
        assert_eq!(sim.opens(), 1);
    }
}
