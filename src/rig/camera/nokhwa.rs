//! Cameras through `nokhwa` (cargo feature `nokhwa`): the fallback for platforms without V4L2
//! or Aravis (AVFoundation on macOS, Media Foundation on Windows; on Linux nokhwa wraps V4L2
//! through the `v4l` crate). On Linux use the `v4l2` backend: it has the driver's frame
//! counter, the exposure control and the stamps' meaning, which nokhwa does not pass on.
//!
//! What nokhwa cannot do, and what this backend does instead (docs/nokhwa.md):
//! - **No trigger.** Free-run only: frames are matched to patterns by timestamp after the
//!   settle time. A software or external trigger is refused when the mode is set.
//! - **No frame counter.** `sequence` counts the frames nokhwa delivers, so a frame the driver
//!   or the camera dropped leaves no gap: dropped frames are not seen, only late or stale ones.
//!   The accepted settings say so (`frame_counter`).
//! - **No absolute exposure.** nokhwa's `Exposure` is the platform's own unit (V4L2's
//!   `exposure`, Media Foundation's log₂ seconds). `exposure_us` is not set; the frame
//!   interval is reported as the exposure, and the platform's exposure control can be set by
//!   name in `[rig.camera] controls` (on Linux `exposure_time_absolute`, 100 µs units).
//! - **Automatic modes** are turned off where the platform offers them as a control by one of
//!   the usual names (`auto_exposure`, `gain_automatic`, `white_balance_automatic`, ...); where
//!   none is found the accepted settings say the mode may still be automatic.
//! - **No wait with a timeout.** nokhwa's `frame()` blocks until a frame comes, so the camera
//!   lives on a thread of its own and [`Camera::receive`] waits on a channel with the
//!   timeout. A camera that stops delivering leaves that thread blocked in nokhwa until the
//!   device comes back or the process exits; the session gets its timeout error either way.
//! - **Pixels.** `GRAY` (8-bit counts), `YUYV` (converted to RGB assuming BT.601 limited range:
//!   nokhwa reports no colorimetry), `RGB3` and `BGR3`; rows are taken as packed (nokhwa
//!   reports no stride). MJPEG and NV12 are refused. On Linux nokhwa knows 8-bit grey by the
//!   fourcc `GRAY`, which V4L2 drivers call `GREY`, so a grey V4L2 camera does not open here,
//!   nor one left in a format nokhwa does not know (set it first: `v4l2-ctl -v pixelformat=YUYV`).
//! - **Panics.** nokhwa and `v4l` 0.14 panic on some driver answers (unknown control types,
//!   a failed STREAMOFF). Every call runs under `catch_unwind` on the camera's thread, and the
//!   panic becomes this device's error, logged, not printed.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, SyncSender, TryRecvError};
use std::sync::{Arc, Once};
use std::time::Duration;

use nokhwa::utils::{
    ApiBackend, CameraFormat, CameraIndex, ControlValueDescription, ControlValueSetter,
    FrameFormat, RequestedFormat, RequestedFormatType,
};
use serde::Serialize;
use tracing::{debug, error, info, warn};

use super::pixels::{self, Layout, YuvMatrix};
use super::{
    control_name, unsupported_mode, AcceptedCameraSettings, Camera, CameraInfo, CameraSettings,
    DeviceSetting, Frame, TimestampKind, TriggerMode,
};
use crate::image::Image;
use crate::rig::clock::{Clock, HostTime};
use crate::rig::{CameraConfig, DeviceError};

/// The name of the threads nokhwa runs on; the panic hook knows them by it.
const THREAD_NAME: &str = "skinrig-nokhwa";
/// How long opening, configuring or starting the camera may take on its thread.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(15);
/// How long dropping the camera waits for its thread to close the device.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(3);

/// The formats this backend takes, in order of preference at equal size: raw counts first.
const RAW_FORMATS: [FrameFormat; 4] = [
    FrameFormat::GRAY,
    FrameFormat::RAWRGB,
    FrameFormat::RAWBGR,
    FrameFormat::YUYV,
];

/// One camera as nokhwa lists it.
#[derive(Debug, Clone, Serialize)]
pub struct NokhwaDevice {
    /// What `[rig.camera] device` (or `nokhwa:<id>`) takes.
    pub id: String,
    pub name: String,
    pub description: String,
    #[serde(skip_serializing_if = "String::is_empty")]
    pub misc: String,
}

/// Routes panics on nokhwa's threads to the log (as this device's error) instead of stderr;
/// every other thread keeps the hook it had.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if std::thread::current().name() == Some(THREAD_NAME) {
                debug!("nokhwa panicked: {info}");
            } else {
                previous(info);
            }
        }));
    });
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic with no message".into())
}

/// Runs one nokhwa call, turning a panic inside it into an error.
fn guarded<T>(what: &str, f: impl FnOnce() -> T) -> Result<T, String> {
    catch_unwind(AssertUnwindSafe(f))
        .map_err(|p| format!("nokhwa panicked in {what}: {}", panic_text(p.as_ref())))
}

/// Runs `f` on a nokhwa thread and waits for its answer.
fn on_thread<T: Send + 'static>(
    what: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, String> {
    install_panic_hook();
    let (tx, rx) = mpsc::channel();
    let what_owned = what.to_string();
    std::thread::Builder::new()
        .name(THREAD_NAME.into())
        .spawn(move || {
            let _ = tx.send(guarded(&what_owned, f));
        })
        .map_err(|e| format!("cannot start a thread for {what}: {e}"))?;
    match rx.recv_timeout(REQUEST_TIMEOUT) {
        Ok(r) => r,
        Err(_) => Err(format!(
            "{what} did not answer within {} s",
            REQUEST_TIMEOUT.as_secs()
        )),
    }
}

/// Every camera nokhwa finds on this platform's native backend.
pub fn list() -> Result<Vec<NokhwaDevice>, DeviceError> {
    let r = on_thread("nokhwa::query", || nokhwa::query(ApiBackend::Auto))
        .map_err(|e| DeviceError::failed("nokhwa", e))?
        .map_err(|e| DeviceError::failed("nokhwa", format!("cannot list cameras: {e}")))?;
    Ok(r.into_iter()
        .map(|c| NokhwaDevice {
            id: c.index().as_string(),
            name: c.human_name(),
            description: c.description().to_string(),
            misc: c.misc(),
        })
        .collect())
}

/// `None` → 0; `3`, `nokhwa:3` or (Linux) `/dev/video3` → 3.
pub fn parse_index(device: Option<&str>) -> Result<u32, String> {
    let Some(d) = device else { return Ok(0) };
    let d = d.strip_prefix("nokhwa:").unwrap_or(d).trim();
    let digits = d.strip_prefix("/dev/video").unwrap_or(d);
    digits.parse::<u32>().map_err(|_| {
        format!(
            "`{d}` is not a nokhwa camera index: use the id `skinrig cameras` lists (0, 1, ...){}",
            if cfg!(target_os = "linux") {
                " or /dev/videoN"
            } else {
                ""
            }
        )
    })
}

/// The name a user writes for a nokhwa format.
pub fn format_name(f: FrameFormat) -> &'static str {
    match f {
        FrameFormat::GRAY => "GRAY",
        FrameFormat::YUYV => "YUYV",
        FrameFormat::RAWRGB => "RGB3",
        FrameFormat::RAWBGR => "BGR3",
        FrameFormat::MJPEG => "MJPG",
        FrameFormat::NV12 => "NV12",
    }
}

/// `[rig.camera] pixel_format` as a nokhwa format this backend takes.
pub fn parse_format(text: &str) -> Result<FrameFormat, String> {
    match text.trim().to_ascii_uppercase().as_str() {
        "GRAY" | "GREY" | "MONO8" => Ok(FrameFormat::GRAY),
        "YUYV" | "YUY2" => Ok(FrameFormat::YUYV),
        "RGB3" | "RGB" | "RGB24" => Ok(FrameFormat::RAWRGB),
        "BGR3" | "BGR" | "BGR24" => Ok(FrameFormat::RAWBGR),
        "MJPG" | "MJPEG" | "JPEG" => Err(format!(
            "{text} is compressed: a lossy codec is no measurement format; use GRAY, YUYV, RGB3 or BGR3"
        )),
        "NV12" => Err(format!(
            "{text} (planar 4:2:0) is not decoded by this backend; use GRAY, YUYV, RGB3 or BGR3"
        )),
        _ => Err(format!(
            "{text} is not a format nokhwa delivers; use GRAY, YUYV, RGB3 or BGR3"
        )),
    }
}

/// How a nokhwa format's bytes are laid out (`None`: refused).
pub fn layout_of(f: FrameFormat) -> Option<Layout> {
    match f {
        FrameFormat::GRAY => Some(Layout::Mono8 { cfa: None }),
        FrameFormat::YUYV => Some(Layout::Yuv422 {
            order: [0, 1, 2, 3],
            matrix: YuvMatrix::BT601,
        }),
        FrameFormat::RAWRGB => Some(Layout::Rgb24 { order: [0, 1, 2] }),
        FrameFormat::RAWBGR => Some(Layout::Rgb24 { order: [2, 1, 0] }),
        FrameFormat::MJPEG | FrameFormat::NV12 => None,
    }
}

/// What the config asks of the format.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FormatWish {
    pub format: Option<FrameFormat>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub frame_rate_hz: Option<f64>,
}

/// Picks among what the camera offers: the asked format (else raw counts before YUYV), the
/// size nearest the asked one (else the largest), then the frame rate nearest the asked one
/// (else the highest). `Err` lists what was offered.
pub fn choose_format(offered: &[CameraFormat], wish: &FormatWish) -> Result<CameraFormat, String> {
    let usable: Vec<CameraFormat> = offered
        .iter()
        .copied()
        .filter(|f| layout_of(f.format()).is_some())
        .filter(|f| wish.format.is_none_or(|w| w == f.format()))
        .filter(|f| f.width() > 0 && f.height() > 0 && f.frame_rate() > 0)
        .collect();
    if usable.is_empty() {
        let mut names: Vec<&str> = offered.iter().map(|f| format_name(f.format())).collect();
        names.sort_unstable();
        names.dedup();
        let asked = wish
            .format
            .map(|f| format!("{} is not offered", format_name(f)))
            .unwrap_or_else(|| "no raw format is offered".into());
        return Err(format!(
            "{asked}; the camera offers through nokhwa: {}",
            if names.is_empty() {
                "nothing".to_string()
            } else {
                names.join(", ")
            }
        ));
    }
    let size_key = |f: &CameraFormat| -> i128 {
        let (w, h) = (i128::from(f.width()), i128::from(f.height()));
        match (wish.width, wish.height) {
            (None, None) => -(w * h),
            (aw, ah) => {
                let dw = aw.map_or(0, |a| w - i128::from(a));
                let dh = ah.map_or(0, |a| h - i128::from(a));
                dw * dw + dh * dh
            }
        }
    };
    let rank = |f: &CameraFormat| RAW_FORMATS.iter().position(|r| *r == f.format());
    let fps_key = |f: &CameraFormat| -> i64 {
        let fps = f64::from(f.frame_rate());
        match wish.frame_rate_hz {
            Some(want) => ((fps - want).abs() * 1000.0) as i64,
            None => -(f.frame_rate() as i64),
        }
    };
    usable
        .into_iter()
        .min_by_key(|f| (size_key(f), rank(f), fps_key(f)))
        .ok_or_else(|| "no format".into())
}

/// Automatic modes to turn off, by the names platforms give them, and the value that means
/// "manual" (V4L2's `auto_exposure` menu: 1).
const AUTO_CONTROLS: [(&str, i64, &str); 8] = [
    ("auto_exposure", 1, "exposure"),
    ("exposure_auto", 1, "exposure"),
    ("exposure_auto_priority", 0, "exposure"),
    ("gain_automatic", 0, "gain"),
    ("autogain", 0, "gain"),
    ("auto_gain", 0, "gain"),
    ("white_balance_automatic", 0, "white balance"),
    ("white_balance_temperature_auto", 0, "white balance"),
];

/// One control as the camera's thread reports it.
#[derive(Debug, Clone)]
struct ControlState {
    key: String,
    name: String,
    value: Option<String>,
    boolean: bool,
}

fn value_text(v: &ControlValueDescription) -> Option<String> {
    match v {
        ControlValueDescription::Integer { value, .. }
        | ControlValueDescription::IntegerRange { value, .. } => Some(value.to_string()),
        ControlValueDescription::Boolean { value, .. } => {
            Some(if *value { "1" } else { "0" }.to_string())
        }
        ControlValueDescription::Float { value, .. }
        | ControlValueDescription::FloatRange { value, .. } => Some(value.to_string()),
        ControlValueDescription::Enum { value, .. } => Some(value.to_string()),
        ControlValueDescription::String { value, .. } => Some(value.clone()),
        _ => None,
    }
}

/// What the camera's thread opened.
#[derive(Debug, Clone)]
struct Opened {
    name: String,
    backend: String,
    format: CameraFormat,
    layout: Layout,
    settings: Vec<DeviceSetting>,
}

/// Work for the camera's thread.
enum Request {
    /// Writes these controls (by [`control_name`]) in order and reads every control back.
    Configure {
        writes: Vec<(String, i64)>,
        reply: Sender<Result<ConfigureReport, String>>,
    },
    /// Opens the stream.
    Start { reply: Sender<Result<(), String>> },
}

#[derive(Debug, Clone, Default)]
struct ConfigureReport {
    /// Every control after the writes.
    controls: Vec<ControlState>,
    /// Per write: the error, where nokhwa reported one.
    write_errors: BTreeMap<String, String>,
    /// Why the control list could not be read, where it could not.
    list_error: Option<String>,
}

/// A delivered frame, or why the stream ended.
enum Delivery {
    Frame {
        count: u64,
        image: Image,
        /// The buffer's stamp as nokhwa gives it: wall-clock ns since the epoch.
        stamp_realtime_ns: Option<u64>,
        /// When the thread got it, on the rig's clock.
        received_ns: u64,
    },
    Ended {
        reason: String,
        gone: bool,
    },
}

#[derive(Debug, Default)]
struct Counters {
    delivered: AtomicU64,
    short_buffers: AtomicU64,
    /// Frames nokhwa delivered while skinrig's queue was full: discarded, the newest first.
    queue_overflow: AtomicU64,
}

/// Whether a nokhwa error text means the device went away.
fn looks_gone(text: &str) -> bool {
    let t = text.to_ascii_lowercase();
    t.contains("no such device") || t.contains("enodev") || t.contains("os error 19")
}

struct Worker {
    cam: nokhwa::Camera,
    clock: Arc<dyn Clock>,
    layout: Layout,
    width: usize,
    height: usize,
    counters: Arc<Counters>,
    streaming: bool,
    count: u64,
}

impl Worker {
    fn open(
        index: u32,
        wish: FormatWish,
        clock: Arc<dyn Clock>,
        counters: Arc<Counters>,
    ) -> Result<(Self, Opened), String> {
        let requested = RequestedFormat::with_formats(RequestedFormatType::None, &RAW_FORMATS);
        let mut cam = guarded("Camera::new", || {
            nokhwa::Camera::new(CameraIndex::Index(index), requested)
        })?
        .map_err(|e| {
            format!(
                "nokhwa cannot open camera {index}: {e} (it opens only a camera offering GRAY, YUYV, RGB3 or BGR3 and currently set to a format nokhwa knows; see `skinrig cameras`)"
            )
        })?;
        let offered = guarded("compatible_camera_formats", || {
            cam.compatible_camera_formats()
        })?
        .map_err(|e| format!("cannot list the camera's formats: {e}"))?;
        let chosen = choose_format(&offered, &wish)?;
        if cam.camera_format() != chosen {
            // nokhwa reports "Rejected" where the driver merely adjusted: what it holds is
            // read back below either way.
            let exact =
                RequestedFormat::with_formats(RequestedFormatType::Exact(chosen), &RAW_FORMATS);
            if let Err(e) = guarded("set_camera_requset", || cam.set_camera_requset(exact))? {
                warn!("nokhwa camera {index}: setting {chosen}: {e}");
            }
        }
        let accepted = guarded("refresh_camera_format", || cam.refresh_camera_format())?
            .map_err(|e| format!("cannot read the format back: {e}"))?;
        let layout = layout_of(accepted.format()).ok_or_else(|| {
            format!(
                "the camera switched to {}, which this backend does not decode",
                format_name(accepted.format())
            )
        })?;
        let info = cam.info().clone();
        let name = info.human_name();
        let backend = match cam.backend() {
            ApiBackend::Auto => nokhwa::native_api_backend().unwrap_or(ApiBackend::Auto),
            b => b,
        };
        let backend = format!("{backend:?}");
        let asked_size = match (wish.width, wish.height) {
            (None, None) => None,
            (w, h) => Some(format!(
                "{}x{}",
                w.map_or("*".into(), |v| v.to_string()),
                h.map_or("*".into(), |v| v.to_string())
            )),
        };
        let fname = format_name(accepted.format());
        let settings = vec![
            DeviceSetting::new("backend", None, Some(format!("nokhwa ({backend})"))),
            DeviceSetting::new("device", None, Some(format!("{index}: {name}"))).with_note(
                format!("{} {}", info.description(), info.misc())
                    .trim()
                    .to_string(),
            ),
            DeviceSetting::new(
                "pixel_format",
                wish.format.map(|f| format_name(f).to_string()),
                Some(fname.to_string()),
            ),
            DeviceSetting::new(
                "size",
                asked_size,
                Some(format!("{}x{}", accepted.width(), accepted.height())),
            ),
            DeviceSetting::new(
                "frame_rate_hz",
                wish.frame_rate_hz.map(|f| f.to_string()),
                Some(accepted.frame_rate().to_string()),
            ),
            DeviceSetting::new("conversion", None, Some(layout.conversion(fname))).with_note(
                "rows taken as packed (nokhwa reports no stride); YUYV as BT.601 limited range (nokhwa reports no colorimetry)",
            ),
            DeviceSetting::new("frame_counter", None, Some("counted by skinrig".into()))
                .with_note("nokhwa passes on no driver sequence number: a frame the camera or driver drops leaves no gap and is not counted as lost"),
            DeviceSetting::new("timestamp", None, Some("buffer stamp as nokhwa gives it, else the host's receive time".into()))
                .with_note("taken as the end of the frame: the exposure start is estimated one frame interval earlier"),
        ];
        info!(
            "nokhwa camera {index}: {name} via {backend}, {fname} {}x{} at {} fps",
            accepted.width(),
            accepted.height(),
            accepted.frame_rate()
        );
        let opened = Opened {
            name,
            backend,
            format: accepted,
            layout,
            settings,
        };
        let worker = Worker {
            cam,
            clock,
            layout,
            width: accepted.width() as usize,
            height: accepted.height() as usize,
            counters,
            streaming: false,
            count: 0,
        };
        Ok((worker, opened))
    }

    /// Every control nokhwa can read, with nokhwa's handle for it.
    fn controls(&self) -> Result<Vec<(ControlState, nokhwa::utils::KnownCameraControl)>, String> {
        let list = guarded("camera_controls", || self.cam.camera_controls())?
            .map_err(|e| format!("cannot read the controls: {e}"))?;
        Ok(list
            .into_iter()
            .map(|c| {
                let state = ControlState {
                    key: control_name(c.name()),
                    name: c.name().to_string(),
                    value: value_text(c.description()),
                    boolean: matches!(c.description(), ControlValueDescription::Boolean { .. }),
                };
                (state, c.control())
            })
            .collect())
    }

    fn configure(&mut self, writes: &[(String, i64)]) -> ConfigureReport {
        let mut report = ConfigureReport::default();
        let before = match self.controls() {
            Ok(c) => c,
            Err(e) => {
                report.list_error = Some(e);
                return report;
            }
        };
        if writes.is_empty() {
            report.controls = before.into_iter().map(|(c, _)| c).collect();
            return report;
        }
        for (key, value) in writes {
            let Some((state, id)) = before.iter().find(|(c, _)| &c.key == key) else {
                report
                    .write_errors
                    .insert(key.clone(), "no such control".into());
                continue;
            };
            let setter = if state.boolean {
                ControlValueSetter::Boolean(*value != 0)
            } else {
                ControlValueSetter::Integer(*value)
            };
            let id = *id;
            match guarded("set_camera_control", || {
                self.cam.set_camera_control(id, setter)
            }) {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    report.write_errors.insert(key.clone(), e.to_string());
                }
                Err(p) => {
                    report.write_errors.insert(key.clone(), p);
                }
            }
        }
        match self.controls() {
            Ok(c) => report.controls = c.into_iter().map(|(c, _)| c).collect(),
            Err(e) => report.list_error = Some(e),
        }
        report
    }

    fn start(&mut self) -> Result<(), String> {
        if self.streaming {
            return Ok(());
        }
        guarded("open_stream", || self.cam.open_stream())?
            .map_err(|e| format!("cannot start the stream: {e}"))?;
        self.streaming = true;
        Ok(())
    }

    /// One frame from nokhwa (blocks until it comes).
    fn next(&mut self) -> Result<Option<Delivery>, (String, bool)> {
        let buffer = match guarded("frame", || self.cam.frame()) {
            Ok(Ok(b)) => b,
            Ok(Err(e)) => {
                let text = e.to_string();
                let gone = looks_gone(&text);
                return Err((text, gone));
            }
            Err(p) => return Err((p, false)),
        };
        let received_ns = self.clock.now_ns();
        let stamp_realtime_ns = buffer
            .capture_timestamp()
            .and_then(|d| u64::try_from(d.as_nanos()).ok())
            .filter(|&ns| ns > 0);
        let row = self.layout.row_bytes(self.width);
        match pixels::decode(&self.layout, self.width, self.height, row, buffer.buffer()) {
            Ok(image) => {
                let count = self.count;
                self.count += 1;
                self.counters.delivered.fetch_add(1, Ordering::Relaxed);
                Ok(Some(Delivery::Frame {
                    count,
                    image,
                    stamp_realtime_ns,
                    received_ns,
                }))
            }
            Err(why) => {
                self.counters.short_buffers.fetch_add(1, Ordering::Relaxed);
                warn!("nokhwa frame discarded: {why}");
                Ok(None)
            }
        }
    }

    fn stop(&mut self) {
        if self.streaming {
            self.streaming = false;
            match guarded("stop_stream", || self.cam.stop_stream()) {
                Ok(Ok(())) => {}
                Ok(Err(e)) => warn!("nokhwa: stopping the stream: {e}"),
                Err(p) => warn!("nokhwa: stopping the stream: {p}"),
            }
        }
    }

    /// Serves requests, and streams once started, until `stop` is set or the camera is
    /// dropped.
    fn run(
        mut self,
        requests: Receiver<Request>,
        frames: SyncSender<Delivery>,
        stop: Arc<AtomicBool>,
    ) {
        loop {
            if stop.load(Ordering::Acquire) {
                break;
            }
            let request = if self.streaming {
                match requests.try_recv() {
                    Ok(r) => Some(r),
                    Err(TryRecvError::Empty) => None,
                    Err(TryRecvError::Disconnected) => break,
                }
            } else {
                match requests.recv_timeout(Duration::from_millis(100)) {
                    Ok(r) => Some(r),
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            };
            match request {
                Some(Request::Configure { writes, reply }) => {
                    let _ = reply.send(Ok(self.configure(&writes)));
                    continue;
                }
                Some(Request::Start { reply }) => {
                    let _ = reply.send(self.start());
                    continue;
                }
                None => {}
            }
            match self.next() {
                Ok(Some(d)) => match frames.try_send(d) {
                    Ok(()) => {}
                    Err(mpsc::TrySendError::Full(_)) => {
                        self.counters.queue_overflow.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(mpsc::TrySendError::Disconnected(_)) => break,
                },
                Ok(None) => {}
                Err((reason, gone)) => {
                    error!("nokhwa stream ended: {reason}");
                    self.streaming = false;
                    // Blocking: the reader must see why, after the frames queued before it.
                    let _ = frames.send(Delivery::Ended { reason, gone });
                    break;
                }
            }
        }
        self.stop();
    }
}

/// A camera opened through nokhwa; see the module notes.
pub struct NokhwaCamera {
    device: String,
    info: CameraInfo,
    interval_ns: u64,
    requested_controls: BTreeMap<String, i64>,
    open_settings: Vec<DeviceSetting>,
    requests: Option<Sender<Request>>,
    frames: Receiver<Delivery>,
    stop: Arc<AtomicBool>,
    done: Receiver<()>,
    counters: Arc<Counters>,
    clock: Arc<dyn Clock>,
    ended: Option<(String, bool)>,
    mode: Option<TriggerMode>,
}

impl std::fmt::Debug for NokhwaCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NokhwaCamera")
            .field("device", &self.device)
            .field("info", &self.info)
            .finish_non_exhaustive()
    }
}

impl NokhwaCamera {
    /// Opens `settings.device` (an index; `None`: 0) at the format `settings` asks for, or
    /// the nearest one the camera offers.
    pub fn open(settings: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Self, DeviceError> {
        let config_err = |setting: &str, reason: String| DeviceError::Config {
            setting: setting.into(),
            reason,
        };
        let index = parse_index(settings.device.as_deref())
            .map_err(|r| config_err("rig.camera.device", r))?;
        let format = settings
            .pixel_format
            .as_deref()
            .map(parse_format)
            .transpose()
            .map_err(|r| config_err("rig.camera.pixel_format", r))?;
        let wish = FormatWish {
            format,
            width: settings.width,
            height: settings.height,
            frame_rate_hz: settings.frame_rate_hz,
        };
        let device = format!("nokhwa:{index}");
        install_panic_hook();
        let counters = Arc::new(Counters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (open_tx, open_rx) = mpsc::channel();
        let (req_tx, req_rx) = mpsc::channel();
        let (frame_tx, frame_rx) = mpsc::sync_channel(settings.buffers as usize);
        let (done_tx, done_rx) = mpsc::channel();
        {
            let clock = clock.clone();
            let counters = counters.clone();
            let stop = stop.clone();
            std::thread::Builder::new()
                .name(THREAD_NAME.into())
                .spawn(move || {
                    match Worker::open(index, wish, clock, counters) {
                        Ok((worker, opened)) => {
                            if open_tx.send(Ok(opened)).is_ok() {
                                worker.run(req_rx, frame_tx, stop);
                            }
                        }
                        Err(e) => {
                            let _ = open_tx.send(Err(e));
                        }
                    }
                    let _ = done_tx.send(());
                })
                .map_err(|e| {
                    DeviceError::failed(&device, format!("cannot start the camera thread: {e}"))
                })?;
        }
        let opened = match open_rx.recv_timeout(REQUEST_TIMEOUT) {
            Ok(Ok(o)) => o,
            Ok(Err(reason)) => {
                return Err(if looks_gone(&reason) {
                    DeviceError::Disconnected { device, reason }
                } else {
                    DeviceError::failed(&device, reason)
                })
            }
            Err(_) => {
                stop.store(true, Ordering::Release);
                return Err(DeviceError::Timeout {
                    device,
                    what: "nokhwa to open the camera".into(),
                    waited_ms: REQUEST_TIMEOUT.as_secs_f64() * 1e3,
                });
            }
        };
        let fps = opened.format.frame_rate().max(1);
        let interval_ns = 1_000_000_000 / u64::from(fps);
        let info = CameraInfo {
            name: format!("{} (nokhwa {}, {})", opened.name, index, opened.backend),
            width: opened.format.width() as usize,
            height: opened.format.height() as usize,
            channels: opened.layout.channels(),
            bit_depth: opened.layout.bit_depth(),
        };
        Ok(Self {
            device,
            info,
            interval_ns,
            requested_controls: settings.controls.clone(),
            open_settings: opened.settings,
            requests: Some(req_tx),
            frames: frame_rx,
            stop,
            done: done_rx,
            counters,
            clock,
            ended: None,
            mode: None,
        })
    }

    fn ask<T>(
        &self,
        what: &str,
        make: impl FnOnce(Sender<Result<T, String>>) -> Request,
    ) -> Result<T, DeviceError> {
        if let Some((reason, gone)) = &self.ended {
            return Err(self.ended_error(reason, *gone));
        }
        let (tx, rx) = mpsc::channel();
        let sent = self
            .requests
            .as_ref()
            .is_some_and(|r| r.send(make(tx)).is_ok());
        if !sent {
            return Err(DeviceError::failed(
                &self.device,
                "the camera's thread has ended",
            ));
        }
        match rx.recv_timeout(REQUEST_TIMEOUT) {
            Ok(r) => r.map_err(|e| DeviceError::failed(&self.device, format!("{what}: {e}"))),
            Err(RecvTimeoutError::Timeout) => Err(DeviceError::Timeout {
                device: self.device.clone(),
                what: what.into(),
                waited_ms: REQUEST_TIMEOUT.as_secs_f64() * 1e3,
            }),
            Err(RecvTimeoutError::Disconnected) => Err(DeviceError::failed(
                &self.device,
                format!("{what}: the camera's thread ended"),
            )),
        }
    }

    fn ended_error(&self, reason: &str, gone: bool) -> DeviceError {
        if gone {
            DeviceError::Disconnected {
                device: self.device.clone(),
                reason: reason.to_string(),
            }
        } else {
            DeviceError::failed(&self.device, format!("the stream ended: {reason}"))
        }
    }

    pub fn frame_interval_ns(&self) -> u64 {
        self.interval_ns
    }
}

/// The exposure start and what the stamp marks, from nokhwa's stamp (mapped onto the rig's
/// clock where it can be) or the receive time.
fn exposure_start(
    clock: &dyn Clock,
    stamp_realtime_ns: Option<u64>,
    received_ns: u64,
    interval_ns: u64,
) -> (u64, TimestampKind) {
    // A stamp after its own receipt is no stamp of this frame's end (a clock step).
    match stamp_realtime_ns
        .and_then(|ns| clock.from_host_ns(HostTime::Realtime(ns)))
        .filter(|&t| t <= received_ns)
    {
        Some(end) => (end.saturating_sub(interval_ns), TimestampKind::EndOfFrame),
        None => (
            received_ns.saturating_sub(interval_ns),
            TimestampKind::HostReceive,
        ),
    }
}

impl Camera for NokhwaCamera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    /// The start is estimated one frame interval before the stamp (or the receive time).
    fn timestamp_uncertainty_ns(&self) -> u64 {
        self.interval_ns
    }

    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError> {
        settings.check_device_units("nokhwa's", &self.device, " (by the camera's own name)")?;
        // First what the camera has, to pick the automatic modes it offers.
        let first = self.ask("reading the controls", |reply| Request::Configure {
            writes: Vec::new(),
            reply,
        })?;
        let mut writes: Vec<(String, i64)> = Vec::new();
        let mut autos: Vec<(&str, &str)> = Vec::new();
        for (key, manual, what) in AUTO_CONTROLS {
            if first.controls.iter().any(|c| c.key == key)
                && !self.requested_controls.contains_key(key)
            {
                writes.push((key.to_string(), manual));
                autos.push((key, what));
            }
        }
        for (key, &value) in &self.requested_controls {
            let k = control_name(key);
            if first.list_error.is_none() && !first.controls.iter().any(|c| c.key == k) {
                let names: Vec<&str> = first.controls.iter().map(|c| c.key.as_str()).collect();
                return Err(DeviceError::Config {
                    setting: format!("rig.camera.controls.{key}"),
                    reason: format!(
                        "{} has no control `{key}`; it has: {}",
                        self.device,
                        if names.is_empty() {
                            "none".to_string()
                        } else {
                            names.join(", ")
                        }
                    ),
                });
            }
            writes.push((k, value));
        }
        let report = self.ask("setting the controls", |reply| Request::Configure {
            writes: writes.clone(),
            reply,
        })?;
        let mut out = self.open_settings.clone();
        if let Some(e) = &report.list_error {
            warn!("{}: {e}", self.device);
            out.push(
                DeviceSetting::new("controls", None, None).with_note(format!(
                    "{e}: no control could be read or set, automatic modes included"
                )),
            );
            if !self.requested_controls.is_empty() {
                return Err(DeviceError::failed(
                    &self.device,
                    format!("the controls asked in [rig.camera] controls cannot be set: {e}"),
                ));
            }
        }
        for (key, value) in &writes {
            let now = report.controls.iter().find(|c| &c.key == key);
            let accepted = now.and_then(|c| c.value.clone());
            let mut s = DeviceSetting::new(key, Some(value.to_string()), accepted.clone());
            let user = self
                .requested_controls
                .keys()
                .any(|k| control_name(k) == *key);
            match report.write_errors.get(key) {
                Some(e) if accepted.as_deref() == Some(value.to_string().as_str()) => {
                    s = s.with_note(format!("nokhwa reported `{e}`, but it reads back as asked"));
                }
                Some(e) if user => {
                    return Err(DeviceError::Config {
                        setting: format!("rig.camera.controls.{key}"),
                        reason: format!(
                            "{} did not take {key} = {value}: {e} (it reads {})",
                            self.device,
                            accepted.as_deref().unwrap_or("nothing")
                        ),
                    });
                }
                Some(e) => {
                    warn!("{}: cannot turn {key} off: {e}", self.device);
                    s = s.with_note(format!("could not be set ({e}): still automatic"));
                }
                None if accepted.as_deref() != Some(value.to_string().as_str()) => {
                    s = s.with_note("the camera holds another value than asked");
                }
                None => {}
            }
            if let Some(c) = now {
                if c.name != *key {
                    s.note = Some(match s.note {
                        Some(n) => format!("{} ({n})", c.name),
                        None => c.name.clone(),
                    });
                }
            }
            out.push(s);
        }
        if report.list_error.is_none() {
            for what in ["exposure", "gain", "white balance"] {
                if !autos.iter().any(|(_, w)| *w == what)
                    && !AUTO_CONTROLS.iter().any(|(k, _, w)| {
                        *w == what
                            && self
                                .requested_controls
                                .keys()
                                .any(|r| control_name(r) == *k)
                    })
                {
                    out.push(
                        DeviceSetting::new(&format!("automatic {what}"), None, None).with_note(
                            format!("no control by a known name turns automatic {what} off: it may still be automatic"),
                        ),
                    );
                }
            }
        }
        let interval_us = self.interval_ns as f64 / 1e3;
        out.push(
            DeviceSetting::new(
                "exposure_us",
                Some(settings.exposure_us.to_string()),
                Some(interval_us.to_string()),
            )
            .with_note("nokhwa has no absolute exposure: the frame interval is reported as the exposure; set the platform's exposure control by name in [rig.camera] controls"),
        );
        out.push(
            DeviceSetting::new("gain_db", Some(settings.gain_db.to_string()), Some("0".into()))
                .with_note("nokhwa's gain is in the platform's units: the raw gain control, where there is one, is recorded by name"),
        );
        if let Some(g) = report.controls.iter().find(|c| c.key == "gain") {
            if !writes.iter().any(|(k, _)| k == "gain") {
                out.push(DeviceSetting::new("gain", None, g.value.clone()));
            }
        }
        Ok(AcceptedCameraSettings {
            exposure_us: interval_us,
            gain_db: 0.0,
            settings: out,
        })
    }

    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError> {
        match mode {
            TriggerMode::FreeRun => {}
            _ => {
                return Err(unsupported_mode(
                    &self.info.name,
                    mode,
                    "nokhwa has no trigger: use free-run (frames matched by timestamp), or the v4l2 or aravis backend",
                ))
            }
        }
        if self.mode.is_none() {
            self.ask("starting the stream", |reply| Request::Start { reply })?;
        }
        self.mode = Some(mode.clone());
        Ok(())
    }

    fn software_trigger(&mut self) -> Result<(), DeviceError> {
        Err(unsupported_mode(
            &self.info.name,
            &TriggerMode::Software,
            "nokhwa has no trigger",
        ))
    }

    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
        if let Some((reason, gone)) = &self.ended {
            return Err(self.ended_error(reason, *gone));
        }
        if self.mode.is_none() {
            return Err(DeviceError::failed(
                &self.device,
                "not streaming: set_trigger_mode starts the stream",
            ));
        }
        match self.frames.recv_timeout(Duration::from_nanos(timeout_ns)) {
            Ok(Delivery::Frame {
                count,
                image,
                stamp_realtime_ns,
                received_ns,
            }) => {
                let (exposure_start_ns, timestamp) = exposure_start(
                    self.clock.as_ref(),
                    stamp_realtime_ns,
                    received_ns,
                    self.interval_ns,
                );
                debug!(sequence = count, exposure_start_ns, "nokhwa frame received");
                Ok(Frame {
                    sequence: count,
                    exposure_start_ns,
                    exposure_us: self.interval_ns as f64 / 1e3,
                    timestamp,
                    image,
                })
            }
            Ok(Delivery::Ended { reason, gone }) => {
                let err = self.ended_error(&reason, gone);
                self.ended = Some((reason, gone));
                Err(err)
            }
            Err(RecvTimeoutError::Timeout) => Err(DeviceError::Timeout {
                device: self.device.clone(),
                what: "a frame".into(),
                waited_ms: timeout_ns as f64 / 1e6,
            }),
            Err(RecvTimeoutError::Disconnected) => {
                let reason = "the camera's thread ended".to_string();
                self.ended = Some((reason.clone(), false));
                Err(self.ended_error(&reason, false))
            }
        }
    }

    fn stream_stats(&self) -> BTreeMap<String, u64> {
        let c = &self.counters;
        BTreeMap::from([
            ("delivered".into(), c.delivered.load(Ordering::Relaxed)),
            (
                "short_buffers".into(),
                c.short_buffers.load(Ordering::Relaxed),
            ),
            (
                "queue_overflow".into(),
                c.queue_overflow.load(Ordering::Relaxed),
            ),
        ])
    }
}

impl Drop for NokhwaCamera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        self.requests = None;
        // Let the thread see the stop flag even when it waits to hand over a frame.
        while self.frames.try_recv().is_ok() {}
        if self.done.recv_timeout(CLOSE_TIMEOUT).is_err() {
            warn!(
                "{}: nokhwa did not close the camera within {} s (blocked waiting for a frame); its thread is left to end with the process",
                self.device,
                CLOSE_TIMEOUT.as_secs()
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::clock::SystemClock;
    use nokhwa::utils::Resolution;

    fn fmt(w: u32, h: u32, f: FrameFormat, fps: u32) -> CameraFormat {
        CameraFormat::new(Resolution::new(w, h), f, fps)
    }

    #[test]
    fn indices_parse_from_ids_and_linux_nodes() {
        assert_eq!(parse_index(None), Ok(0));
        assert_eq!(parse_index(Some("2")), Ok(2));
        assert_eq!(parse_index(Some("nokhwa:1")), Ok(1));
        assert_eq!(parse_index(Some("/dev/video3")), Ok(3));
        let e = parse_index(Some("usb-cam")).unwrap_err();
        assert!(
            e.contains("usb-cam") && e.contains("skinrig cameras"),
            "{e}"
        );
    }

    #[test]
    fn format_names_parse_and_compressed_ones_are_refused() {
        assert_eq!(parse_format("grey"), Ok(FrameFormat::GRAY));
        assert_eq!(parse_format("YUYV"), Ok(FrameFormat::YUYV));
        assert_eq!(parse_format("BGR3"), Ok(FrameFormat::RAWBGR));
        assert!(parse_format("MJPG").unwrap_err().contains("lossy"));
        assert!(parse_format("NV12").unwrap_err().contains("not decoded"));
        assert!(parse_format("Y16").unwrap_err().contains("GRAY, YUYV"));
        for f in RAW_FORMATS {
            assert!(layout_of(f).is_some());
            assert_eq!(parse_format(format_name(f)), Ok(f));
        }
        assert!(layout_of(FrameFormat::MJPEG).is_none());
    }

    #[test]
    fn the_format_nearest_the_wish_is_chosen() {
        let offered = [
            fmt(1920, 1080, FrameFormat::MJPEG, 30),
            fmt(640, 480, FrameFormat::YUYV, 30),
            fmt(640, 480, FrameFormat::YUYV, 15),
            fmt(1280, 720, FrameFormat::YUYV, 10),
            fmt(640, 480, FrameFormat::RAWRGB, 30),
            fmt(320, 240, FrameFormat::GRAY, 60),
        ];
        // Nothing asked: the largest raw size, raw counts before YUYV, the highest rate.
        let c = choose_format(&offered, &FormatWish::default()).unwrap();
        assert_eq!(c, fmt(1280, 720, FrameFormat::YUYV, 10));
        // A size: nearest it; at equal size RGB before YUYV.
        let wish = FormatWish {
            width: Some(600),
            height: Some(500),
            ..FormatWish::default()
        };
        assert_eq!(
            choose_format(&offered, &wish).unwrap(),
            fmt(640, 480, FrameFormat::RAWRGB, 30)
        );
        // A format and a rate.
        let wish = FormatWish {
            format: Some(FrameFormat::YUYV),
            width: Some(640),
            height: Some(480),
            frame_rate_hz: Some(14.0),
        };
        assert_eq!(
            choose_format(&offered, &wish).unwrap(),
            fmt(640, 480, FrameFormat::YUYV, 15)
        );
        // Only a compressed format offered: refused, saying what is offered.
        let e = choose_format(&offered[..1], &FormatWish::default()).unwrap_err();
        assert!(e.contains("no raw format") && e.contains("MJPG"), "{e}");
        let wish = FormatWish {
            format: Some(FrameFormat::RAWBGR),
            ..FormatWish::default()
        };
        let e = choose_format(&offered, &wish).unwrap_err();
        assert!(
            e.contains("BGR3 is not offered") && e.contains("YUYV"),
            "{e}"
        );
    }

    #[test]
    fn stamps_map_onto_the_rig_clock_or_fall_back_to_receipt() {
        let clock = SystemClock::new();
        let received = clock.now_ns() + 50_000_000;
        let interval = 40_000_000;
        // No stamp: the receive time less one interval.
        let (start, kind) = exposure_start(&clock, None, received, interval);
        assert_eq!(
            (start, kind),
            (received - interval, TimestampKind::HostReceive)
        );
        // A wall-clock stamp maps to within a millisecond of the rig clock's reading then
        // (the clock is new: its origin is less than a stamp's age behind it).
        let rig_before = clock.now_ns();
        let wall_now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        let rig_now = clock.now_ns();
        let (end, kind) = exposure_start(&clock, Some(wall_now), rig_now + 1_000_000, 0);
        assert_eq!(kind, TimestampKind::EndOfFrame);
        assert!(
            end + 1_000_000 >= rig_before && end <= rig_now + 1_000_000,
            "{end} vs {rig_before}..{rig_now}"
        );
        let (start, _) = exposure_start(&clock, Some(wall_now), rig_now + 1_000_000, 1_000);
        assert_eq!(start, end.saturating_sub(1_000));
        // A stamp after the receipt is not trusted.
        let (_, kind) = exposure_start(&clock, Some(wall_now + 10_000_000_000), rig_now, interval);
        assert_eq!(kind, TimestampKind::HostReceive);
    }

    #[test]
    fn a_panic_inside_nokhwa_becomes_an_error() {
        install_panic_hook();
        let r = on_thread("a test call", || -> u32 { panic!("v4l said no") });
        let e = r.unwrap_err();
        assert!(
            e.contains("a test call") && e.contains("v4l said no"),
            "{e}"
        );
    }

    #[test]
    fn opening_a_missing_camera_fails_cleanly() {
        let cfg = CameraConfig {
            kind: crate::rig::CameraBackend::Nokhwa,
            device: Some("57".into()),
            ..CameraConfig::default()
        };
        let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
        let e = NokhwaCamera::open(&cfg, clock).unwrap_err().to_string();
        assert!(e.contains("nokhwa:57"), "{e}");
    }
}
