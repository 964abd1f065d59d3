//! The serial trigger box: a microcontroller on a serial port that sends each trigger pulse
//! to the camera's trigger input when told to, and says when it has (docs/trigger.md has the
//! protocol, the wiring and how to flash `firmware/skinrig-trigger`).
//!
//! [`SerialTrigger::open`] opens the port exclusively, waits for the box's `READY` line (opening
//! the port resets most Arduino-class boards) or, when none comes, asks `ID?`; it checks the
//! protocol id and version and reads the box's pulse counter. Each [`SerialTrigger::pulse`]
//! (what [`Trigger::fire`] does) sends `PULSE <width_us>` and waits for `OK <n>`: `n` must be
//! the counter's next value. A box that resets mid-session (a `READY` line, or a counter that
//! went back) fails the pulse and every later one: the frames around it cannot be trusted.
//! Lines that are not the protocol's are skipped with a warning, up to a bound.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use serialport::SerialPort;

use super::{Fired, FrameMatching, Trigger, TriggerInfo, TriggerKind, TriggerSettings};
use crate::rig::camera::{Camera, TriggerMode};
use crate::rig::clock::Clock;
use crate::rig::DeviceError;

/// The protocol's name, the first word after `READY`/`ID`.
pub const PROTOCOL_ID: &str = "skinrig-trigger";
/// The protocol major version this controller speaks; any minor version of it is accepted.
pub const PROTOCOL_MAJOR: u32 = 1;
/// The protocol version this controller, the simulator and the reference firmware implement.
pub const PROTOCOL_VERSION: &str = "1.0";
/// The longest line a box must accept, `\n` included.
pub const BOX_MAX_LINE_BYTES: usize = 64;
/// Widest `PULSE`/`TRAIN` pulse, µs.
pub const MAX_PULSE_WIDTH_US: u32 = 1_000_000;
/// Longest `DELAY`, µs.
pub const MAX_DELAY_US: u32 = 1_000_000;
/// How long a box in `SYNC 1` waits for the sync edge before `ERR sync timeout`, ms.
pub const SYNC_TIMEOUT_MS: u32 = 1_000;
/// Most pulses in one `TRAIN`.
pub const MAX_TRAIN_PULSES: u32 = 10_000;
/// Longest `TRAIN` (pulses × period), µs.
pub const MAX_TRAIN_DURATION_US: u64 = 10_000_000;

/// Replies are short; anything longer is noise (a wrong baud rate, another device) and is cut
/// here so that an endless line cannot grow the buffer.
const MAX_REPLY_LINE_BYTES: usize = 128;
/// How many lines that are not the awaited reply one wait skips before giving up: a box that
/// talks this much nonsense is not a skinrig-trigger box, or not at this baud rate.
const MAX_SKIPPED_LINES: usize = 16;
/// The same bound in bytes, for noise without newlines.
const MAX_SKIPPED_BYTES: usize = 4096;

/// A line the box sends, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BoxLine {
    /// `READY skinrig-trigger <version> [detail]`: the box has just reset.
    Ready(Identity),
    /// `ID skinrig-trigger <version> [detail]`: the answer to `ID?`.
    Id(Identity),
    /// `COUNT <n>`: pulses since reset.
    Count(u64),
    /// `OK <n>`: a pulse (or the last pulse of a train) was sent; `n` is its counter.
    Ok(u64),
    /// `ERR <reason>`: the command was refused (nothing was pulsed).
    Err(String),
    /// `DELAY <us>`: the delay in force.
    Delay(u32),
    /// `SYNC <0|1>`: whether pulses wait for the sync input.
    Sync(bool),
}

/// What a box says it is: `skinrig-trigger 1.0 [detail]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// The protocol id (`skinrig-trigger` for a box this controller can drive).
    pub id: String,
    /// `<major>.<minor>` (anything after a `+` or `-` is the firmware's own build tag).
    pub version: String,
    /// Free text after the version (board, build); recorded, not interpreted.
    pub detail: String,
}

impl Identity {
    /// `id version [detail]`, as the manifest records it.
    pub fn text(&self) -> String {
        if self.detail.is_empty() {
            format!("{} {}", self.id, self.version)
        } else {
            format!("{} {} {}", self.id, self.version, self.detail)
        }
    }

    /// The protocol major version, when the version starts with one.
    pub fn major(&self) -> Option<u32> {
        let digits: String = self
            .version
            .chars()
            .take_while(|c| c.is_ascii_digit())
            .collect();
        digits.parse().ok()
    }
}

fn parse_identity(rest: &[&str]) -> Option<Identity> {
    match rest {
        [id, version, detail @ ..] => Some(Identity {
            id: (*id).to_string(),
            version: (*version).to_string(),
            detail: detail.join(" "),
        }),
        _ => None,
    }
}

/// Parses one line from the box (without its `\n`; a trailing `\r` is ignored). `Err` says why
/// the line is not the protocol's.
pub fn parse_box_line(raw: &[u8]) -> Result<BoxLine, String> {
    let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
    if let Some(b) = raw
        .iter()
        .find(|&&b| !(0x20..0x7f).contains(&b) && b != b'\t')
    {
        return Err(format!("byte 0x{b:02x} is not printable ASCII"));
    }
    // Checked printable ASCII above, so this cannot fail; an empty string would only make the
    // line unknown.
    let text = std::str::from_utf8(raw).unwrap_or_default();
    let words: Vec<&str> = text.split_whitespace().collect();
    let number = |w: &[&str]| -> Option<u64> {
        match w {
            [n] if n.bytes().all(|b| b.is_ascii_digit()) => n.parse().ok(),
            _ => None,
        }
    };
    let parsed = match words.as_slice() {
        ["READY", rest @ ..] => parse_identity(rest).map(BoxLine::Ready),
        ["ID", rest @ ..] => parse_identity(rest).map(BoxLine::Id),
        ["COUNT", rest @ ..] => number(rest).map(BoxLine::Count),
        ["OK", rest @ ..] => number(rest).map(BoxLine::Ok),
        ["ERR", rest @ ..] => Some(BoxLine::Err(rest.join(" "))),
        ["DELAY", rest @ ..] => number(rest)
            .and_then(|n| u32::try_from(n).ok())
            .map(BoxLine::Delay),
        ["SYNC", "0"] => Some(BoxLine::Sync(false)),
        ["SYNC", "1"] => Some(BoxLine::Sync(true)),
        [] => return Err("empty line".into()),
        _ => None,
    };
    parsed.ok_or_else(|| "not a line of the protocol".into())
}

/// A line's bytes as a short printable excerpt, for logs and errors: other bytes than
/// printable ASCII are shown escaped (`\xff`), the `\r` before the newline is left out.
fn excerpt(raw: &[u8]) -> String {
    let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
    let mut s = String::new();
    for (i, &b) in raw.iter().enumerate() {
        if s.len() >= 48 {
            if i < raw.len() {
                s.push('…');
            }
            break;
        }
        s.extend(std::ascii::escape_default(b).map(char::from));
    }
    s
}

fn plural(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

/// What the line reader got.
enum RawLine {
    /// A whole line, without its `\n`.
    Line(Vec<u8>),
    /// Bytes of an over-long line, thrown away (`first`: this is the start of that line).
    Discarded { bytes: usize, first: bool },
}

/// Why a read or write did not complete.
enum LinkError {
    Disconnected(String),
    /// The port took nothing for the whole timeout (its output buffer stays full).
    WriteStuck(Duration),
}

/// The port and the bytes read from it that are not yet a line.
struct Link {
    port: Box<dyn SerialPort>,
    rx: Vec<u8>,
    /// The rest of an over-long line is being thrown away up to its newline.
    discarding: bool,
}

fn is_retry(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock
    )
}

impl Link {
    /// One read, waiting at most `timeout` (zero: only what has arrived). Returns the bytes
    /// read; 0 when none came in time.
    fn fill(&mut self, timeout: Duration) -> Result<usize, LinkError> {
        if let Err(e) = self.port.set_timeout(timeout) {
            return Err(LinkError::Disconnected(format!(
                "cannot set the timeout: {e}"
            )));
        }
        let mut buf = [0u8; 256];
        match self.port.read(&mut buf) {
            // A tty reads 0 bytes only at end of file: the other end hung up.
            Ok(0) => Err(LinkError::Disconnected("read: end of file".into())),
            Ok(n) => {
                self.rx.extend_from_slice(&buf[..n]);
                Ok(n)
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut || is_retry(&e) => Ok(0),
            // EIO, ENXIO, a hang-up (the USB adapter unplugged, the PTY master closed): nothing
            // more will come from this port.
            Err(e) => Err(LinkError::Disconnected(format!("read: {e}"))),
        }
    }

    /// The next line from what has been read, without reading.
    fn take_line(&mut self) -> Option<RawLine> {
        if let Some(pos) = self.rx.iter().position(|&b| b == b'\n') {
            let mut line: Vec<u8> = self.rx.drain(..=pos).collect();
            line.pop();
            if self.discarding {
                self.discarding = false;
                return Some(RawLine::Discarded {
                    bytes: line.len() + 1,
                    first: false,
                });
            }
            if line.len() > MAX_REPLY_LINE_BYTES {
                return Some(RawLine::Discarded {
                    bytes: line.len() + 1,
                    first: true,
                });
            }
            return Some(RawLine::Line(line));
        }
        if self.rx.len() > MAX_REPLY_LINE_BYTES {
            let bytes = self.rx.len();
            self.rx.clear();
            let first = !self.discarding;
            self.discarding = true;
            return Some(RawLine::Discarded { bytes, first });
        }
        None
    }

    /// The next line, reading until `deadline`; `None` when the deadline passed first.
    fn next_line(&mut self, deadline: Instant) -> Result<Option<RawLine>, LinkError> {
        loop {
            if let Some(line) = self.take_line() {
                return Ok(Some(line));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.fill(deadline - now)?;
        }
    }

    fn send(&mut self, line: &str, timeout: Duration) -> Result<(), LinkError> {
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        if let Err(e) = self.port.set_timeout(timeout) {
            return Err(LinkError::Disconnected(format!(
                "cannot set the timeout: {e}"
            )));
        }
        let mut rest = bytes.as_slice();
        while !rest.is_empty() {
            match self.port.write(rest) {
                Ok(0) => return Err(LinkError::Disconnected("write: wrote nothing".into())),
                Ok(n) => rest = &rest[n..],
                Err(e) if is_retry(&e) => {}
                // The output buffer stayed full for the whole timeout: the port is not
                // draining (a USB adapter with no device behind it, flow control stuck).
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                    return Err(LinkError::WriteStuck(timeout))
                }
                Err(e) => return Err(LinkError::Disconnected(format!("write: {e}"))),
            }
        }
        Ok(())
    }
}

/// What one wait does with a parsed line.
enum Step<T> {
    Done(T),
    /// A line of the protocol, but not an answer to this command: skipped (and counted).
    Skip,
    /// The box refused the command (`ERR`): nothing was pulsed, later commands are unaffected.
    Refused(DeviceError),
    /// The box can no longer be trusted (it reset, its counter jumped): this command and every
    /// later one fail.
    Broken(DeviceError),
}

/// What a box said about itself when it was opened.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BoxIdentity {
    /// The port path it was opened on.
    pub port: String,
    /// The line that identified it (`READY …` or `ID …`), as received.
    pub line: String,
    /// `skinrig-trigger <version> [detail]`.
    pub identity: String,
    /// The protocol version it speaks.
    pub version: String,
    /// Whether it announced itself with `READY` after the port opened (the open reset it);
    /// otherwise it answered `ID?`.
    pub ready_on_open: bool,
    /// Its pulse counter when opened (0 after a reset).
    pub count_at_open: u64,
}

/// Why a box is no longer used.
#[derive(Debug, Clone)]
struct Broken {
    disconnected: bool,
    reason: String,
}

/// A skinrig-trigger box on a serial port.
pub struct SerialTrigger {
    link: Link,
    /// "trigger box on /dev/ttyACM0", for logs and errors.
    device: String,
    identity: BoxIdentity,
    baud: u32,
    pulse_width_us: u32,
    reply_timeout: Duration,
    line: String,
    /// The box's counter as last seen (its value after the last acknowledged pulse).
    count: u64,
    /// Pulses acknowledged since the port was opened.
    pulses: u64,
    delay_us: u32,
    sync: bool,
    /// A reply did not come in time: it may still be on its way, so the counter is read again
    /// (`COUNT?`) before the next command.
    needs_resync: bool,
    /// Set once the box's pulses can no longer be trusted (it reset mid-session, its counter
    /// jumped, the port went away): every later command fails with it.
    broken: Option<Broken>,
}

impl std::fmt::Debug for SerialTrigger {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialTrigger")
            .field("device", &self.device)
            .field("identity", &self.identity)
            .field("count", &self.count)
            .field("pulses", &self.pulses)
            .finish_non_exhaustive()
    }
}

fn ms_duration(ms: f64) -> Duration {
    Duration::from_nanos(crate::rig::clock::ms_to_ns(ms))
}

fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

fn open_error(port: &str, e: &serialport::Error) -> DeviceError {
    let hint = match e.kind() {
        serialport::ErrorKind::NoDevice => {
            " — the port is busy: another program has it open (a serial monitor, ModemManager, \
             another skinrig)"
        }
        serialport::ErrorKind::Io(std::io::ErrorKind::NotFound) => {
            " — no such port: is the box plugged in? (`ls /dev/ttyACM* /dev/ttyUSB*`, or the \
             udev name /dev/skinrig-trigger, docs/trigger.md)"
        }
        serialport::ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            " — permission denied: add your user to the `dialout` group and log in again \
             (docs/trigger.md)"
        }
        _ => "",
    };
    DeviceError::failed(
        format!("trigger box on {port}"),
        format!("cannot open the port: {e}{hint}"),
    )
}

fn reset_error(device: &str, what: &str, pulses: u64, last: u64) -> DeviceError {
    // The counter differs from the pulses sent in this session when the open did not reset
    // the box.
    let counter = if last == pulses {
        String::new()
    } else {
        format!(" (its counter was {last})")
    };
    DeviceError::failed(
        device.to_string(),
        format!(
            "reset mid-session: {what} after {pulses} pulses{counter}; the last exposure is not \
             trusted"
        ),
    )
}

/// [`reset_error`] for a box that announced its reset with `READY`.
fn ready_error(device: &str, id: &Identity, pulses: u64, last: u64) -> DeviceError {
    reset_error(
        device,
        &format!("it sent `READY {}`", id.text()),
        pulses,
        last,
    )
}

impl SerialTrigger {
    /// Opens the box on `settings.port`, identifies it and reads its counter. Waits at most
    /// `ready_timeout_ms` for `READY`, then `reply_timeout_ms` for each answer.
    pub fn open(settings: &TriggerSettings) -> Result<Self, DeviceError> {
        let port = settings
            .port
            .as_deref()
            .filter(|p| !p.trim().is_empty())
            .ok_or_else(|| DeviceError::Config {
                setting: "rig.trigger.port".into(),
                reason: "the serial trigger box needs its port, e.g. port = \"/dev/ttyACM0\""
                    .into(),
            })?;
        let checked = TriggerSettings {
            kind: TriggerKind::Serial,
            ..settings.clone()
        };
        checked.validate().map_err(|reason| DeviceError::Config {
            setting: "rig.trigger".into(),
            reason,
        })?;
        let reply_timeout = ms_duration(settings.reply_timeout_ms);
        let ready_timeout = ms_duration(settings.ready_timeout_ms);
        let device = format!("trigger box on {port}");
        // Exclusive (serialport's default): a second program writing to the box would make
        // its counter meaningless.
        let opened = serialport::new(port, settings.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(reply_timeout)
            .open()
            .map_err(|e| open_error(port, &e))?;
        tracing::debug!(%device, baud = settings.baud, "port open; waiting for the box");
        let mut trigger = Self {
            link: Link {
                port: opened,
                rx: Vec::new(),
                discarding: false,
            },
            device,
            identity: BoxIdentity {
                port: port.to_string(),
                line: String::new(),
                identity: String::new(),
                version: String::new(),
                ready_on_open: false,
                count_at_open: 0,
            },
            baud: settings.baud,
            pulse_width_us: settings.pulse_width_us,
            reply_timeout,
            line: settings.line.clone(),
            count: 0,
            pulses: 0,
            delay_us: 0,
            sync: false,
            needs_resync: false,
            broken: None,
        };
        trigger.handshake(ready_timeout)?;
        tracing::info!(
            device = %trigger.device,
            identity = %trigger.identity.identity,
            ready_on_open = trigger.identity.ready_on_open,
            count = trigger.count,
            "trigger box identified"
        );
        Ok(trigger)
    }

    /// What the box said about itself when opened.
    pub fn identity(&self) -> &BoxIdentity {
        &self.identity
    }

    /// The box's pulse counter as last seen.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Pulses acknowledged since the port was opened.
    pub fn pulses_acknowledged(&self) -> u64 {
        self.pulses
    }

    /// The width [`Self::pulse`] sends, µs.
    pub fn pulse_width_us(&self) -> u32 {
        self.pulse_width_us
    }

    /// Changes the width of later pulses (1 µs ..= 1 s).
    pub fn set_pulse_width_us(&mut self, width_us: u32) -> Result<(), DeviceError> {
        if !(1..=MAX_PULSE_WIDTH_US).contains(&width_us) {
            return Err(DeviceError::Config {
                setting: "rig.trigger.pulse_width_us".into(),
                reason: format!("must be in 1..={MAX_PULSE_WIDTH_US} µs, got {width_us}"),
            });
        }
        self.pulse_width_us = width_us;
        Ok(())
    }

    /// Waits for `READY` (the open reset the box) or asks `ID?`, checks the protocol, reads
    /// the counter.
    fn handshake(&mut self, ready_timeout: Duration) -> Result<(), DeviceError> {
        let ready_deadline = Instant::now() + ready_timeout;
        let ready = self.await_reply("after the port opened", "`READY`", ready_deadline, |l| {
            match l {
                BoxLine::Ready(id) => Step::Done(id),
                // A box that was not reset may still send the late answer to a command of an
                // earlier session.
                _ => Step::Skip,
            }
        });
        let (id, from_ready) = match ready {
            Ok(id) => (id, true),
            Err(DeviceError::Timeout { .. }) => {
                self.needs_resync = false;
                tracing::debug!(device = %self.device, "no READY: asking ID?");
                // The leading empty line ends whatever partial line the box holds (boxes
                // ignore empty lines), so that `ID?` is read as a line of its own.
                self.send("\nID?", "ID?")?;
                let deadline = Instant::now() + self.reply_timeout;
                let device = self.device.clone();
                let context = format!(
                    "in reply to `ID?` (no `READY` came within {:.0} ms of opening the port \
                     either)",
                    ready_timeout.as_secs_f64() * 1e3
                );
                let baud = self.baud;
                self.await_reply(&context, "`ID skinrig-trigger <version>`", deadline, |l| {
                    match l {
                        BoxLine::Id(id) => Step::Done((id, false)),
                        // It reset late (a slow bootloader) and missed `ID?`.
                        BoxLine::Ready(id) => Step::Done((id, true)),
                        BoxLine::Err(reason) => Step::Broken(DeviceError::failed(
                            device.clone(),
                            format!(
                                "answered `ID?` with `ERR {reason}`: not a skinrig-trigger box?"
                            ),
                        )),
                        _ => Step::Skip,
                    }
                })
                .map_err(|e| match e {
                    DeviceError::Timeout {
                        device,
                        what,
                        waited_ms,
                    } => DeviceError::Timeout {
                        device,
                        what: format!(
                            "{what} — is this a skinrig-trigger box (firmware/skinrig-trigger), \
                             at {baud} baud?"
                        ),
                        waited_ms,
                    },
                    other => other,
                })?
            }
            Err(e) => return Err(e),
        };
        let line = format!("{} {}", if from_ready { "READY" } else { "ID" }, id.text());
        if id.id != PROTOCOL_ID {
            return Err(DeviceError::failed(
                self.device.clone(),
                format!("it says `{line}`: not a {PROTOCOL_ID} box"),
            ));
        }
        if id.major() != Some(PROTOCOL_MAJOR) {
            return Err(DeviceError::failed(
                self.device.clone(),
                format!(
                    "it speaks protocol version {} (`{line}`); this skinrig speaks \
                     {PROTOCOL_MAJOR}.x: flash firmware/skinrig-trigger or update skinrig",
                    id.version
                ),
            ));
        }
        self.identity.line = line;
        self.identity.identity = id.text();
        self.identity.version = id.version.clone();
        self.identity.ready_on_open = from_ready;
        // A box that resets a second time while being opened (some boards do, as the port's
        // settings change) is counted from its last READY.
        let count = self.read_count(true)?;
        self.count = count;
        self.identity.count_at_open = count;
        Ok(())
    }

    /// `COUNT?` → `COUNT <n>`, with no interpretation of `n`. `opening`: a `READY` is a second
    /// reset during the handshake (the count is asked again), not a reset mid-session.
    fn read_count(&mut self, opening: bool) -> Result<u64, DeviceError> {
        let mut resets = 0;
        loop {
            self.send("COUNT?", "COUNT?")?;
            let deadline = Instant::now() + self.reply_timeout;
            let device = self.device.clone();
            let (pulses, last) = (self.pulses, self.count);
            let got = self.await_reply(
                "in reply to `COUNT?`",
                "`COUNT <n>`",
                deadline,
                |l| match l {
                    BoxLine::Count(n) => Step::Done(Some(n)),
                    BoxLine::Ready(_) if opening => Step::Done(None),
                    BoxLine::Ready(id) => Step::Broken(ready_error(&device, &id, pulses, last)),
                    BoxLine::Err(reason) => Step::Refused(DeviceError::failed(
                        device.clone(),
                        format!("refused `COUNT?`: `ERR {reason}` (protocol 1.0 boxes answer it)"),
                    )),
                    BoxLine::Ok(n) => {
                        tracing::warn!(%device, count = n, "late `OK` to an earlier command");
                        Step::Skip
                    }
                    _ => Step::Skip,
                },
            )?;
            match got {
                Some(n) => return Ok(n),
                None if resets < 2 => {
                    resets += 1;
                    tracing::debug!(device = %self.device, "the box reset again while opening");
                    self.identity.ready_on_open = true;
                }
                None => {
                    return Err(DeviceError::failed(
                        self.device.clone(),
                        "it keeps resetting (READY after READY) while being opened: check its \
                         power supply and wiring",
                    ))
                }
            }
        }
    }

    /// Reads the box's counter and checks it against what this controller has seen.
    pub fn query_count(&mut self) -> Result<u64, DeviceError> {
        self.check_usable()?;
        let n = self.read_count(false)?;
        self.reconcile(n)?;
        self.needs_resync = false;
        Ok(n)
    }

    /// Sets the delay between the command (or the sync edge) and each pulse, µs.
    pub fn set_delay_us(&mut self, delay_us: u32) -> Result<(), DeviceError> {
        let cmd = format!("DELAY {delay_us}");
        let got = self.setting(&cmd, "`DELAY <us>`", |l| match l {
            BoxLine::Delay(d) => Some(d),
            _ => None,
        })?;
        // The box's value is what it does; keep it for the reply deadlines either way.
        self.delay_us = got;
        if got != delay_us {
            return Err(DeviceError::failed(
                self.device.clone(),
                format!("asked `{cmd}`, the box set DELAY {got}"),
            ));
        }
        Ok(())
    }

    /// Makes each later pulse wait for an edge on the box's sync input (the projector's vsync
    /// or trigger out), or not.
    pub fn set_sync(&mut self, on: bool) -> Result<(), DeviceError> {
        let cmd = format!("SYNC {}", u8::from(on));
        let got = self.setting(&cmd, "`SYNC <0|1>`", |l| match l {
            BoxLine::Sync(s) => Some(s),
            _ => None,
        })?;
        self.sync = got;
        if got != on {
            return Err(DeviceError::failed(
                self.device.clone(),
                format!("asked `{cmd}`, the box answered SYNC {}", u8::from(got)),
            ));
        }
        Ok(())
    }

    fn setting<T>(
        &mut self,
        cmd: &str,
        expect: &str,
        pick: impl Fn(BoxLine) -> Option<T>,
    ) -> Result<T, DeviceError> {
        self.check_usable()?;
        if self.needs_resync {
            self.resync()?;
        }
        self.send(cmd, cmd)?;
        let deadline = Instant::now() + self.reply_timeout;
        let device = self.device.clone();
        let (pulses, last) = (self.pulses, self.count);
        let context = format!("in reply to `{cmd}`");
        self.await_reply(&context, expect, deadline, |l| match l {
            BoxLine::Ready(id) => Step::Broken(ready_error(&device, &id, pulses, last)),
            BoxLine::Err(reason) => Step::Refused(DeviceError::failed(
                device.clone(),
                format!("refused `{cmd}`: `ERR {reason}`"),
            )),
            other => pick(other).map_or(Step::Skip, Step::Done),
        })
    }

    /// Sends one pulse of the configured width and waits until the box says it has sent it.
    /// `fired_ns` is read from `clock` before the command goes out.
    pub fn pulse(&mut self, clock: &dyn Clock) -> Result<Fired, DeviceError> {
        let width = self.pulse_width_us;
        let cmd = format!("PULSE {width}");
        self.command_pulses(&cmd, 1, u64::from(width), clock)
    }

    /// Sends `pulses` pulses of the configured width, one every `period_us`, as one command
    /// (several exposures per pattern, for averaging); returns the last pulse's counter.
    pub fn train(
        &mut self,
        pulses: u32,
        period_us: u32,
        clock: &dyn Clock,
    ) -> Result<Fired, DeviceError> {
        let width = self.pulse_width_us;
        let total_us = u64::from(pulses) * u64::from(period_us);
        if !(1..=MAX_TRAIN_PULSES).contains(&pulses)
            || period_us <= width
            || total_us > MAX_TRAIN_DURATION_US
        {
            return Err(DeviceError::Config {
                setting: "trigger train".into(),
                reason: format!(
                    "{pulses} pulses of {width} µs every {period_us} µs: needs \
                     1..={MAX_TRAIN_PULSES} pulses, a period longer than the width, at most {} s \
                     in all",
                    MAX_TRAIN_DURATION_US / 1_000_000
                ),
            });
        }
        let cmd = format!("TRAIN {pulses} {period_us} {width}");
        self.command_pulses(&cmd, u64::from(pulses), total_us, clock)
    }

    fn command_pulses(
        &mut self,
        cmd: &str,
        pulses: u64,
        busy_us: u64,
        clock: &dyn Clock,
    ) -> Result<Fired, DeviceError> {
        self.check_usable()?;
        if self.needs_resync {
            self.resync()?;
        } else {
            self.check_unsolicited()?;
        }
        let expected = self.count.checked_add(pulses).ok_or_else(|| {
            DeviceError::failed(
                self.device.clone(),
                format!(
                    "the box's pulse counter {} cannot count further",
                    self.count
                ),
            )
        })?;
        let fired_ns = clock.now_ns();
        self.send(cmd, cmd)?;
        // The box answers after the last pulse's trailing edge: allow for the delay, the sync
        // wait and the pulses themselves on top of the reply time.
        let mut busy = Duration::from_micros(busy_us.saturating_add(u64::from(self.delay_us)));
        if self.sync {
            busy += Duration::from_millis(u64::from(SYNC_TIMEOUT_MS));
        }
        let deadline = Instant::now() + self.reply_timeout + busy;
        let device = self.device.clone();
        let (session_pulses, last) = (self.pulses, self.count);
        let context = format!("in reply to `{cmd}`");
        let n = self.await_reply(
            &context,
            &format!("`OK {expected}`"),
            deadline,
            |l| match l {
                BoxLine::Ok(n) if n == expected => Step::Done(n),
                BoxLine::Ok(n) if n < expected => Step::Broken(reset_error(
                    &device,
                    &format!("counter back to {n}"),
                    session_pulses,
                    last,
                )),
                BoxLine::Ok(n) => Step::Broken(DeviceError::failed(
                    device.clone(),
                    format!(
                        "counter jumped from {last} to {n} (expected {expected}): the box sent \
                     pulses this controller did not ask for; the last exposure is not trusted"
                    ),
                )),
                BoxLine::Ready(id) => Step::Broken(ready_error(&device, &id, session_pulses, last)),
                BoxLine::Err(reason) => Step::Refused(DeviceError::failed(
                    device.clone(),
                    format!("refused `{cmd}`: `ERR {reason}` (nothing was pulsed)"),
                )),
                _ => Step::Skip,
            },
        )?;
        self.count = n;
        self.pulses += pulses;
        Ok(Fired { count: n, fired_ns })
    }

    /// Fails if this box can no longer be trusted.
    fn check_usable(&self) -> Result<(), DeviceError> {
        match &self.broken {
            None => Ok(()),
            Some(b) if b.disconnected => Err(DeviceError::Disconnected {
                device: self.device.clone(),
                reason: b.reason.clone(),
            }),
            Some(b) => Err(DeviceError::failed(
                self.device.clone(),
                format!("not fired: earlier, {}; reopen the trigger box", b.reason),
            )),
        }
    }

    /// Marks the box as no longer trusted and returns the error that says why.
    fn break_with(&mut self, e: DeviceError) -> DeviceError {
        let broken = match &e {
            DeviceError::Disconnected { reason, .. } => Broken {
                disconnected: true,
                reason: reason.clone(),
            },
            DeviceError::Failed { reason, .. } => Broken {
                disconnected: false,
                reason: reason.clone(),
            },
            other => Broken {
                disconnected: false,
                reason: other.to_string(),
            },
        };
        self.broken = Some(broken);
        e
    }

    /// After a lost reply: reads the counter (`COUNT?` is answered after any late reply) and
    /// takes a late pulse into account.
    fn resync(&mut self) -> Result<(), DeviceError> {
        let n = self.read_count(false)?;
        self.reconcile(n)?;
        self.needs_resync = false;
        Ok(())
    }

    /// Compares a counter read with `COUNT?` with the last one acknowledged.
    fn reconcile(&mut self, n: u64) -> Result<(), DeviceError> {
        if n == self.count {
            return Ok(());
        }
        if n < self.count {
            let e = reset_error(
                &self.device,
                &format!("counter back to {n}"),
                self.pulses,
                self.count,
            );
            return Err(self.break_with(e));
        }
        if self.needs_resync {
            // The command whose reply was lost did pulse. The frames it exposed are the
            // capture loop's to sort out (they come with no `Fired`).
            tracing::warn!(
                device = %self.device,
                from = self.count,
                to = n,
                "the box pulsed although its reply did not come in time"
            );
            self.pulses += n - self.count;
            self.count = n;
            return Ok(());
        }
        let e = DeviceError::failed(
            self.device.clone(),
            format!(
                "counter jumped from {} to {n}: the box sent pulses this controller did not \
                 ask for; the last exposure is not trusted",
                self.count
            ),
        );
        Err(self.break_with(e))
    }

    /// Before a pulse: what the box sent unasked (a `READY` after a reset between pulses) is
    /// read now, so that a reset is caught before another exposure is fired.
    fn check_unsolicited(&mut self) -> Result<(), DeviceError> {
        let mut skipped = 0usize;
        loop {
            while let Some(line) = self.link.take_line() {
                let raw = match line {
                    RawLine::Line(raw) => raw,
                    RawLine::Discarded { bytes, .. } => {
                        skipped += bytes;
                        continue;
                    }
                };
                skipped += raw.len() + 1;
                match parse_box_line(&raw) {
                    Ok(BoxLine::Ready(id)) => {
                        let e = ready_error(&self.device, &id, self.pulses, self.count);
                        return Err(self.break_with(e));
                    }
                    Ok(other) => {
                        tracing::warn!(device = %self.device, line = ?other, "unasked line from the box, skipped");
                    }
                    Err(_) if raw.strip_suffix(b"\r").unwrap_or(&raw).is_empty() => {}
                    Err(why) => {
                        tracing::warn!(device = %self.device, line = %excerpt(&raw), "skipped: {why}");
                    }
                }
            }
            if skipped > MAX_SKIPPED_BYTES {
                let e = DeviceError::failed(
                    self.device.clone(),
                    format!(
                        "it sent {skipped} bytes unasked between commands: not a skinrig-trigger \
                         box, or not at {} baud?",
                        self.baud
                    ),
                );
                return Err(self.break_with(e));
            }
            match self.link.fill(Duration::ZERO) {
                Ok(0) => return Ok(()),
                Ok(_) => {}
                Err(e) => {
                    let e = self.link_error(e);
                    return Err(self.break_with(e));
                }
            }
        }
    }

    fn link_error(&self, e: LinkError) -> DeviceError {
        match e {
            LinkError::Disconnected(reason) => DeviceError::Disconnected {
                device: self.device.clone(),
                reason: format!(
                    "{reason} (the box was unplugged or powered off, or the port was closed)"
                ),
            },
            LinkError::WriteStuck(waited) => DeviceError::Timeout {
                device: self.device.clone(),
                what: "the port to take a command (its output stays full)".into(),
                waited_ms: waited.as_secs_f64() * 1e3,
            },
        }
    }

    fn send(&mut self, line: &str, shown: &str) -> Result<(), DeviceError> {
        tracing::trace!(device = %self.device, command = shown, "sending");
        let timeout = self.reply_timeout;
        match self.link.send(line, timeout) {
            Ok(()) => Ok(()),
            Err(LinkError::WriteStuck(waited)) => {
                // Part of the command may have gone out: what the box did is read back with
                // COUNT? before the next command.
                self.needs_resync = true;
                Err(self.link_error(LinkError::WriteStuck(waited)))
            }
            Err(e) => {
                let e = self.link_error(e);
                Err(self.break_with(e))
            }
        }
    }

    /// Reads lines until `accept` is done with one, the deadline passes (a
    /// [`DeviceError::Timeout`] naming the port, `expect` and `context`: "in reply to
    /// `PULSE 100`"), or too many lines were not the protocol's.
    fn await_reply<T>(
        &mut self,
        context: &str,
        expect: &str,
        deadline: Instant,
        mut accept: impl FnMut(BoxLine) -> Step<T>,
    ) -> Result<T, DeviceError> {
        let started = Instant::now();
        let (mut lines, mut bytes) = (0usize, 0usize);
        let mut last = String::new();
        loop {
            let got = match self.link.next_line(deadline) {
                Ok(got) => got,
                Err(e) => {
                    let e = self.link_error(e);
                    return Err(self.break_with(e));
                }
            };
            match got {
                None => {
                    self.needs_resync = true;
                    return Err(DeviceError::Timeout {
                        device: self.device.clone(),
                        what: format!("{expect} {context}"),
                        waited_ms: elapsed_ms(started),
                    });
                }
                Some(RawLine::Discarded { bytes: n, first }) => {
                    bytes += n;
                    if first {
                        lines += 1;
                        last = format!("a line over {MAX_REPLY_LINE_BYTES} bytes");
                        tracing::warn!(device = %self.device, "skipping an over-long line");
                    }
                }
                Some(RawLine::Line(raw)) => {
                    bytes += raw.len() + 1;
                    match parse_box_line(&raw) {
                        Ok(line) => match accept(line) {
                            Step::Done(t) => return Ok(t),
                            Step::Refused(e) => return Err(e),
                            Step::Broken(e) => return Err(self.break_with(e)),
                            Step::Skip => {
                                lines += 1;
                                last = excerpt(&raw);
                                tracing::debug!(device = %self.device, line = %last, "not the reply awaited; skipped");
                            }
                        },
                        // Empty lines may come between lines; only their bytes count.
                        Err(_) if raw.strip_suffix(b"\r").unwrap_or(&raw).is_empty() => {}
                        Err(why) => {
                            lines += 1;
                            last = excerpt(&raw);
                            tracing::warn!(device = %self.device, line = %last, "skipping a line: {why}");
                        }
                    }
                }
            }
            if lines > MAX_SKIPPED_LINES || bytes > MAX_SKIPPED_BYTES {
                // The reply may be somewhere in the noise: read the counter before the next
                // command.
                self.needs_resync = true;
                return Err(DeviceError::failed(
                    self.device.clone(),
                    format!(
                        "{} ({}) that are not {expect} while waiting for it {context} (last: \
                         \"{last}\"): is this a skinrig-trigger box, at {} baud?",
                        plural(lines, "line", "lines"),
                        plural(bytes, "byte", "bytes"),
                        self.baud
                    ),
                ));
            }
        }
    }
}

impl Trigger for SerialTrigger {
    fn info(&self) -> TriggerInfo {
        TriggerInfo {
            kind: TriggerKind::Serial,
            name: format!("serial box {}", self.identity.port),
            identity: Some(self.identity.identity.clone()),
            matching: FrameMatching::SequenceAndTimestamp,
        }
    }

    fn camera_mode(&self) -> TriggerMode {
        TriggerMode::External {
            line: self.line.clone(),
        }
    }

    /// Pulses the camera's trigger input through the box; the camera is not touched.
    fn fire(
        &mut self,
        _camera: &mut dyn Camera,
        clock: &dyn Clock,
    ) -> Result<Option<Fired>, DeviceError> {
        self.pulse(clock).map(Some)
    }
}

/// Opens the box `settings` names, identifies it, reads its counter and closes it again.
pub fn probe(settings: &TriggerSettings) -> Result<BoxIdentity, DeviceError> {
    SerialTrigger::open(settings).map(|t| t.identity.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_box_line() {
        let id = |v: &str, d: &str| Identity {
            id: PROTOCOL_ID.into(),
            version: v.into(),
            detail: d.into(),
        };
        assert_eq!(
            parse_box_line(b"READY skinrig-trigger 1.0\r"),
            Ok(BoxLine::Ready(id("1.0", "")))
        );
        assert_eq!(
            parse_box_line(b"ID skinrig-trigger 1.2+teensy41 board rev B"),
            Ok(BoxLine::Id(id("1.2+teensy41", "board rev B")))
        );
        assert_eq!(parse_box_line(b"OK 17"), Ok(BoxLine::Ok(17)));
        assert_eq!(parse_box_line(b"COUNT 0\r"), Ok(BoxLine::Count(0)));
        assert_eq!(
            parse_box_line(b"ERR sync timeout"),
            Ok(BoxLine::Err("sync timeout".into()))
        );
        assert_eq!(parse_box_line(b"DELAY 250"), Ok(BoxLine::Delay(250)));
        assert_eq!(parse_box_line(b"SYNC 1"), Ok(BoxLine::Sync(true)));
        assert_eq!(parse_box_line(b"SYNC 0"), Ok(BoxLine::Sync(false)));
    }

    #[test]
    fn refuses_what_is_not_the_protocol() {
        for bad in [
            &b"OK"[..],
            b"OK -1",
            b"OK +3",
            b"OK 1 2",
            b"OK 99999999999999999999999",
            b"ok 1",
            b"READY",
            b"READY skinrig-trigger",
            b"SYNC 2",
            b"DELAY 9999999999",
            b"hello from the bootloader",
            b"\x00\xffOK 1",
            b"OK 1\x1b",
            b"",
        ] {
            assert!(parse_box_line(bad).is_err(), "{:?}", excerpt(bad));
        }
    }

    #[test]
    fn versions_have_a_major() {
        let v = |s: &str| Identity {
            id: PROTOCOL_ID.into(),
            version: s.into(),
            detail: String::new(),
        };
        assert_eq!(v("1.0").major(), Some(1));
        assert_eq!(v("12.3-rc1").major(), Some(12));
        assert_eq!(v("x1").major(), None);
    }

    #[test]
    fn excerpts_are_short_and_printable() {
        let long = vec![0xffu8; 500];
        let e = excerpt(&long);
        assert!(e.ends_with('…'));
        assert!(e.chars().count() < 60, "{e}");
        assert_eq!(excerpt(b"a\tb\xff\r"), "a\\tb\\xff");
    }
}
