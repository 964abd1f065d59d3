//! Video4Linux2 cameras (cargo feature `v4l2`): UVC webcams, V4L2 machine-vision drivers,
//! capture cards. How a rig user sets one up (permissions, a stable device name, trigger
//! wiring) is in `docs/v4l2.md`; this module is what skinrig does once the node opens.
//!
//! Every ioctl is issued here (`sys.rs`) with the `v4l` crate's videodev2 bindings, not through
//! its higher layers, which 0.14.0 gets wrong in ways that lose frames or panic (see `sys.rs`
//! and `stream.rs`).
//!
//! Opening ([`V4l2Camera::open`]): QUERYCAP (a single-planar video capture device with
//! streaming I/O), then S_FMT with the asked fourcc and size and S_PARM with the asked frame
//! interval, each read back with G_FMT / G_PARM: drivers round sizes and rates to what they
//! offer, and what they *accepted* is what is recorded. A fourcc the driver replaced with
//! another, or one this backend cannot decode (MJPEG and other compressed formats, planar
//! YUV), is a [`DeviceError::Config`] that lists the formats the device offers and the raw ones
//! among them.
//!
//! Controls ([`Camera::configure`]): automatic exposure, gain and white balance are forced off
//! (`auto_exposure` = manual, `gain_automatic` = 0, `white_balance_automatic` = 0) where the
//! device has them; `exposure_time_absolute` (100 µs units) is set from the session's exposure,
//! capped by the frame interval; then each `[rig.camera] controls` entry by its `v4l2-ctl` name,
//! masters of control clusters (flag `update`, e.g. `gain_automatic`) before the rest. Every
//! control is then read back (after all are set: a later one can change an earlier one) and
//! recorded. A control the device lacks is recorded as missing with a note, never faked; with
//! no exposure control the exposure reported is the frame interval, with a note. V4L2 gain is
//! in device units, not dB: a non-zero `gain_db` is refused (set `controls.gain` instead), and
//! `gain_db` is reported as 0 with the raw `gain` beside it.
//!
//! Triggering ([`Camera::set_trigger_mode`]): V4L2 has no standard trigger API. Free-run is the
//! normal mode. `External` is accepted as "the camera is wired to an external trigger and its
//! driver streams what it is triggered to expose" (set the camera's trigger mode with its own
//! controls or tool; V4L2 cannot check it). `Software` is refused. Both modes start mmap
//! streaming with `buffers` buffers.
//!
//! Receiving ([`Camera::receive`]): `poll()` with the timeout, then DQBUF. The buffer is copied
//! out and queued again at once, then decoded (`rig/camera/pixels.rs`). A buffer the driver flags
//! `V4L2_BUF_FLAG_ERROR`, or one shorter than the format needs, is never returned: it is
//! logged, counted ([`Camera::stream_stats`]), queued again, and the wait goes on until the
//! deadline; its sequence number is used up, so the capture loop sees a lost frame. The 32-bit
//! buffer sequence is unwrapped into a `u64`, and a restarted stream continues the count.
//! ENODEV (the device was unplugged; vivid's `disconnect`) is [`DeviceError::Disconnected`],
//! and so is every later call.
//!
//! Timestamps: with `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC` the stamp is `CLOCK_MONOTONIC` and is
//! put on the rig clock ([`Clock::from_host_ns`]). Most drivers stamp the end of the frame
//! (`TSTAMP_SRC_EOF`): the exposure start is then estimated as the stamp minus one frame
//! interval, which errs early, never late, as long as exposure plus read-out fit in a frame
//! interval (they must, for the camera to keep its frame rate). Start-of-exposure stamps
//! (`TSTAMP_SRC_SOE`) are used as they are. Without a monotonic stamp, or on a virtual clock,
//! the rig clock at receive minus one frame interval is used, marked
//! [`TimestampKind::HostReceive`].
//!
//! Streaming stops when the camera is dropped (STREAMOFF, munmap, REQBUFS 0); errors there are
//! logged, never panicked on.

mod colour;
mod controls;
mod list;
mod stream;
mod sys;

pub use controls::{ControlInfo, MenuItem};
pub use list::{list, FrameInterval, FrameSize, V4l2Device, V4l2Format};

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::sync::Arc;
use std::time::Instant;

use tracing::{debug, info, warn};

use super::{
    unsupported_mode, AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, DeviceSetting,
    Frame, TimestampKind, TriggerMode,
};
use crate::rig::camera::pixels::{self, Kind, Layout, YuvMatrix};
use crate::rig::clock::{Clock, HostTime};
use crate::rig::{CameraConfig, DeviceError};
use controls::{
    ControlInfo as Control, CID_AUTOGAIN, CID_AUTO_WHITE_BALANCE, CID_EXPOSURE,
    CID_EXPOSURE_ABSOLUTE, CID_EXPOSURE_AUTO, CID_GAIN, EXPOSURE_MANUAL,
};
use stream::{Stream, StreamError};
use sys::raw;

/// The node opened when `[rig.camera] device` is not given.
pub const DEFAULT_DEVICE: &str = "/dev/video0";

/// Unwraps the driver's 32-bit sequence into a `u64` that keeps counting across wraps and
/// stream restarts.
#[derive(Debug, Default, Clone)]
struct SequenceUnwrapper {
    last: Option<u32>,
    /// Added to the unwrapped driver count: where a restarted stream continues from.
    base: u64,
    wraps: u64,
    last_out: Option<u64>,
}

impl SequenceUnwrapper {
    fn next(&mut self, seq: u32) -> u64 {
        if let Some(last) = self.last {
            // A step back of more than half the range is a wrap; a small one is a re-delivery
            // (reported as such by the capture loop, not hidden here).
            if seq < last && last - seq > u32::MAX / 2 {
                self.wraps += 1;
            }
        }
        self.last = Some(seq);
        let out = self
            .base
            .saturating_add(self.wraps << 32)
            .saturating_add(u64::from(seq));
        self.last_out = Some(out);
        out
    }

    /// A new stream starts its sequence again (at 0 on most drivers): continue after the last
    /// frame delivered.
    fn restart(&mut self) {
        self.base = self.last_out.map_or(self.base, |s| s.saturating_add(1));
        self.last = None;
        self.wraps = 0;
    }
}

/// Counters reported by [`Camera::stream_stats`].
#[derive(Debug, Default, Clone, Copy)]
struct Stats {
    delivered: u64,
    error_buffers: u64,
    short_buffers: u64,
    requeue_failures: u64,
}

/// The accepted format, from G_FMT after S_FMT.
#[derive(Debug, Clone)]
struct Format {
    fourcc_text: String,
    layout: Layout,
    width: usize,
    height: usize,
    bytes_per_line: usize,
}

/// A V4L2 capture device.
pub struct V4l2Camera {
    path: String,
    /// `V4L2 camera /dev/video0`: the device in every error.
    device: String,
    card: String,
    driver: String,
    /// Declared before `file`: the stream (STREAMOFF, munmap) goes before the fd closes.
    stream: Option<Stream>,
    file: File,
    format: Format,
    /// 0 when the driver reports none.
    frame_interval_ns: u64,
    open_settings: Vec<DeviceSetting>,
    controls: Vec<Control>,
    requested_controls: BTreeMap<String, i64>,
    buffers: u32,
    exposure_us: f64,
    clock: Arc<dyn Clock>,
    mode: Option<TriggerMode>,
    sequence: SequenceUnwrapper,
    stats: Stats,
    /// An error found after a frame was already in hand (its buffer could not be queued
    /// again): returned by the next `receive`.
    pending: Option<DeviceError>,
    /// Why the device is gone, once it is.
    gone: Option<String>,
}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Camera")
            .field("path", &self.path)
            .field("card", &self.card)
            .field("format", &self.format.fourcc_text)
            .field("width", &self.format.width)
            .field("height", &self.format.height)
            .finish_non_exhaustive()
    }
}

fn open_node(path: &str, device: &str) -> Result<File, DeviceError> {
    OpenOptions::new()
        .read(true)
        .write(true)
        // Non-blocking: DQBUF never blocks; every wait is a poll() with a timeout.
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| {
            let hint = match e.kind() {
                io::ErrorKind::NotFound => {
                    " (is the camera plugged in? `skinrig cameras` lists the V4L2 nodes)"
                }
                io::ErrorKind::PermissionDenied => {
                    " (add the user to the `video` group, then log in again; see docs/v4l2.md)"
                }
                _ => "",
            };
            DeviceError::failed(device, format!("cannot open {path}: {e}{hint}"))
        })
}

/// The capabilities that apply to this node (`device_caps` where the driver reports them).
fn node_caps(cap: &raw::v4l2_capability) -> u32 {
    if cap.capabilities & raw::V4L2_CAP_DEVICE_CAPS != 0 {
        cap.device_caps
    } else {
        cap.capabilities
    }
}

/// Every fourcc the node offers for video capture, with the driver's description.
fn offered_formats(fd: RawFd) -> Vec<(u32, String)> {
    sys::capture_formats(fd)
        .into_iter()
        .map(|d| (d.pixelformat, sys::c_text(&d.description)))
        .collect()
}

fn fps_text(fps: f64) -> String {
    // 25, 12.5, 29.97: as few digits as the value needs.
    let s = format!("{fps:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn gone_reason(call: &str, e: &io::Error) -> String {
    format!("{call}: {e} (the device was unplugged, or its driver unbound it)")
}

impl V4l2Camera {
    /// Opens `settings.device` (default `/dev/video0`; a `v4l2:` prefix is accepted), checks it
    /// is a streaming capture device and negotiates format, size and frame rate. `clock` is the
    /// rig clock frames are stamped on.
    pub fn open(settings: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Self, DeviceError> {
        let path = settings
            .device
            .as_deref()
            .map(|d| d.strip_prefix("v4l2:").unwrap_or(d))
            .unwrap_or(DEFAULT_DEVICE)
            .to_string();
        let device = format!("V4L2 camera {path}");
        let file = open_node(&path, &device)?;
        let fd = file.as_raw_fd();

        let mut cap: raw::v4l2_capability = sys::zeroed();
        sys::querycap(fd, &mut cap).map_err(|e| {
            DeviceError::failed(
                &device,
                format!("VIDIOC_QUERYCAP failed ({e}): {path} is not a V4L2 device"),
            )
        })?;
        let (driver, card, bus) = (
            sys::c_text(&cap.driver),
            sys::c_text(&cap.card),
            sys::c_text(&cap.bus_info),
        );
        let caps = node_caps(&cap);
        if caps & raw::V4L2_CAP_VIDEO_CAPTURE == 0 {
            let what = if caps & raw::V4L2_CAP_VIDEO_CAPTURE_MPLANE != 0 {
                "a multi-planar capture device, which this backend does not handle"
            } else if caps & raw::V4L2_CAP_META_CAPTURE != 0 {
                "a metadata node (UVC cameras have one beside their video node: try the other /dev/video number)"
            } else {
                "not a video capture device"
            };
            return Err(DeviceError::failed(
                &device,
                format!("{path} ({card}, driver {driver}) is {what}"),
            ));
        }
        if caps & raw::V4L2_CAP_STREAMING == 0 {
            return Err(DeviceError::failed(
                &device,
                format!("{path} ({card}, driver {driver}) has no streaming I/O (read() only), which this backend does not handle"),
            ));
        }

        let offered = offered_formats(fd);
        let offered_list = offered
            .iter()
            .map(|(c, _)| sys::fourcc_text(*c))
            .collect::<Vec<_>>()
            .join(", ");
        let raw_list = offered
            .iter()
            .filter(|(c, _)| matches!(pixels::kind_of(*c, YuvMatrix::BT601), Kind::Raw(_)))
            .map(|(c, _)| sys::fourcc_text(*c))
            .collect::<Vec<_>>()
            .join(", ");

        let requested_fourcc = match settings.pixel_format.as_deref() {
            None => None,
            Some(text) => Some(sys::parse_fourcc(text.trim()).ok_or_else(|| DeviceError::Config {
                setting: "rig.camera.pixel_format".into(),
                reason: format!(
                    "`{text}` is not a fourcc (four characters such as YUYV, GREY, Y16, MJPG); {path} offers: {offered_list}"
                ),
            })?),
        };

        // Format: start from the current one so unasked fields keep the driver's values.
        let mut fmt: raw::v4l2_format = sys::zeroed();
        fmt.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        sys::g_fmt(fd, &mut fmt)
            .map_err(|e| DeviceError::failed(&device, format!("VIDIOC_G_FMT failed: {e}")))?;
        {
            // SAFETY: for VIDEO_CAPTURE the union holds `pix`.
            let pix = unsafe { &mut fmt.fmt.pix };
            if let Some(c) = requested_fourcc {
                pix.pixelformat = c;
            }
            if let Some(w) = settings.width {
                pix.width = w;
            }
            if let Some(h) = settings.height {
                pix.height = h;
            }
            pix.field = raw::v4l2_field_V4L2_FIELD_NONE;
            // Let the driver compute these for the new size.
            pix.bytesperline = 0;
            pix.sizeimage = 0;
        }
        sys::s_fmt(fd, &mut fmt).map_err(|e| {
            let why = if e.raw_os_error() == Some(libc::EBUSY) {
                " (another program is streaming from it)"
            } else {
                ""
            };
            DeviceError::failed(&device, format!("VIDIOC_S_FMT failed: {e}{why}"))
        })?;
        let mut got: raw::v4l2_format = sys::zeroed();
        got.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        sys::g_fmt(fd, &mut got)
            .map_err(|e| DeviceError::failed(&device, format!("VIDIOC_G_FMT failed: {e}")))?;
        // SAFETY: for VIDEO_CAPTURE the union holds `pix`.
        let pix = unsafe { got.fmt.pix };
        let fourcc_text = sys::fourcc_text(pix.pixelformat);
        if let Some(asked) = requested_fourcc {
            if asked != pix.pixelformat {
                return Err(DeviceError::Config {
                    setting: "rig.camera.pixel_format".into(),
                    reason: format!(
                        "{path} ({card}) does not offer {} (the driver switched to {fourcc_text}); it offers: {offered_list}; of those this backend takes: {raw_list}",
                        sys::fourcc_text(asked)
                    ),
                });
            }
        }
        // SAFETY: `ycbcr_enc` and `hsv_enc` share a u32; reading it as ycbcr_enc is what YUV
        // formats mean by it.
        let ycbcr_enc = unsafe { pix.__bindgen_anon_1.ycbcr_enc };
        let matrix = YuvMatrix::from_format(pix.colorspace, ycbcr_enc, pix.quantization);
        let layout = match pixels::kind_of(pix.pixelformat, matrix) {
            Kind::Raw(layout) => layout,
            Kind::Compressed => {
                return Err(DeviceError::Config {
                    setting: "rig.camera.pixel_format".into(),
                    reason: format!(
                        "{path} is set to {fourcc_text}, a compressed format this backend does not decode (a lossy codec is no measurement format); choose one of its raw formats: {raw_list}"
                    ),
                })
            }
            Kind::Unhandled => {
                return Err(DeviceError::Config {
                    setting: "rig.camera.pixel_format".into(),
                    reason: format!(
                        "{path} is set to {fourcc_text}, which this backend does not decode; choose one of: {raw_list}"
                    ),
                })
            }
        };
        let (width, height) = (pix.width as usize, pix.height as usize);
        if width == 0 || height == 0 {
            return Err(DeviceError::failed(
                &device,
                format!("the driver reports an empty frame size {width}x{height}"),
            ));
        }
        let format = Format {
            fourcc_text: fourcc_text.clone(),
            layout,
            width,
            height,
            bytes_per_line: pix.bytesperline as usize,
        };

        let mut open_settings = vec![
            DeviceSetting::new("device", None, Some(path.clone())).with_note(format!(
                "{card}, driver {driver} {}.{}.{}, bus {bus}",
                (cap.version >> 16) & 0xff,
                (cap.version >> 8) & 0xff,
                cap.version & 0xff
            )),
            DeviceSetting::new(
                "pixel_format",
                settings.pixel_format.clone(),
                Some(fourcc_text.clone()),
            ),
        ];
        for (name, asked, accepted) in [
            ("width", settings.width, pix.width),
            ("height", settings.height, pix.height),
        ] {
            let mut s = DeviceSetting::new(
                name,
                asked.map(|v| v.to_string()),
                Some(accepted.to_string()),
            );
            if asked.is_some_and(|a| a != accepted) {
                s = s.with_note("the driver adjusted the size to one it supports");
            }
            open_settings.push(s);
        }
        open_settings.push(DeviceSetting::new(
            "bytes_per_line",
            None,
            Some(pix.bytesperline.to_string()),
        ));
        let field = if pix.field == raw::v4l2_field_V4L2_FIELD_NONE {
            DeviceSetting::new(
                "field",
                Some("none".into()),
                Some("none (progressive)".into()),
            )
        } else {
            warn!(
                field = pix.field,
                "{device}: the driver delivers interlaced fields"
            );
            DeviceSetting::new("field", Some("none".into()), Some(format!("{}", pix.field)))
                .with_note("the driver would not deliver progressive frames: each frame holds interlaced fields")
        };
        open_settings.push(field);

        let (frame_interval_ns, rate) = negotiate_frame_rate(fd, &device, settings.frame_rate_hz)?;
        open_settings.push(rate);
        open_settings.push(
            DeviceSetting::new("conversion", None, Some(layout.conversion(&fourcc_text)))
                .with_note(format!(
                    "{} channel(s), {} bits",
                    layout.channels(),
                    layout.bit_depth()
                )),
        );

        let controls = controls::enumerate(fd).unwrap_or_else(|e| {
            warn!("{device}: listing controls failed ({e}); continuing without them");
            Vec::new()
        });
        info!(
            "{device}: {card} ({driver}), {fourcc_text} {width}x{height}, frame interval {:.3} ms, {} controls",
            frame_interval_ns as f64 / 1e6,
            controls.len()
        );
        Ok(Self {
            path,
            device,
            card,
            driver,
            stream: None,
            file,
            format,
            frame_interval_ns,
            open_settings,
            controls,
            requested_controls: settings.controls.clone(),
            buffers: settings.buffers,
            exposure_us: frame_interval_ns as f64 / 1e3,
            clock,
            mode: None,
            sequence: SequenceUnwrapper::default(),
            stats: Stats::default(),
            pending: None,
            gone: None,
        })
    }

    fn fd(&self) -> RawFd {
        self.file.as_raw_fd()
    }

    /// The node's path (`/dev/video0`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The accepted fourcc (`YUYV`).
    pub fn pixel_format(&self) -> &str {
        &self.format.fourcc_text
    }

    /// The frame interval the driver accepted, ns (0 where it reports none).
    pub fn frame_interval_ns(&self) -> u64 {
        self.frame_interval_ns
    }

    /// An ioctl error as a device error: ENODEV marks the camera gone for good.
    fn io_error(&mut self, call: &str, e: &io::Error) -> DeviceError {
        if sys::is_gone(e) {
            let reason = gone_reason(call, e);
            self.gone = Some(reason.clone());
            self.stream_lost();
            DeviceError::Disconnected {
                device: self.device.clone(),
                reason,
            }
        } else {
            DeviceError::failed(&self.device, format!("{call} failed: {e}"))
        }
    }

    fn stream_error(&mut self, e: &StreamError) -> DeviceError {
        self.io_error(e.call, &e.error)
    }

    /// After a disconnect the stream is useless; dropping it now unmaps the buffers (STREAMOFF
    /// answers ENODEV, logged at debug level).
    fn stream_lost(&mut self) {
        self.stream = None;
    }

    fn check_present(&self) -> Result<(), DeviceError> {
        match &self.gone {
            Some(reason) => Err(DeviceError::Disconnected {
                device: self.device.clone(),
                reason: reason.clone(),
            }),
            None => Ok(()),
        }
    }

    fn control(&self, id: u32) -> Option<&Control> {
        self.controls.iter().find(|c| c.id == id)
    }

    /// Sets one control; the read-back happens after all are set.
    fn write_control(&mut self, c: &Control, value: i64, setting: &str) -> Result<(), DeviceError> {
        if let Some(why) = controls::unsettable_reason(c, value) {
            return Err(DeviceError::Config {
                setting: setting.into(),
                reason: format!("{} cannot be set to {value}: {why}", c.describe()),
            });
        }
        match controls::write(self.fd(), c, value) {
            Ok(()) => {
                debug!("{}: set {} = {value}", self.device, c.name);
                Ok(())
            }
            Err(e) if sys::is_gone(&e) => Err(self.io_error("VIDIOC_S_CTRL", &e)),
            Err(e) => {
                let why = match e.raw_os_error() {
                    Some(libc::ERANGE) | Some(libc::EINVAL) => format!(
                        "the driver refused {value} ({e}); range {}..{} step {}",
                        c.minimum, c.maximum, c.step
                    ),
                    Some(libc::EACCES) => format!(
                        "the driver refused the write ({e}): the control is read-only or inactive now"
                    ),
                    Some(libc::EBUSY) => format!(
                        "the driver refused the write ({e}): the control cannot change while streaming"
                    ),
                    _ => format!("VIDIOC_S_CTRL failed: {e}"),
                };
                Err(DeviceError::Config {
                    setting: setting.into(),
                    reason: format!("{} on {}: {why}", c.describe(), self.path),
                })
            }
        }
    }

    /// Reads one control back into a setting record.
    fn read_back(
        &mut self,
        c: &Control,
        requested: Option<i64>,
    ) -> Result<DeviceSetting, DeviceError> {
        let asked = requested.map(|v| v.to_string());
        if c.is_button() || c.has_flag(raw::V4L2_CTRL_FLAG_WRITE_ONLY) {
            return Ok(DeviceSetting::new(&c.name, asked, None).with_note(format!(
                "{} is write-only (a {}): pressed, nothing to read back",
                c.describe(),
                c.kind
            )));
        }
        match controls::read(self.fd(), c) {
            Ok(v) => {
                let mut s = DeviceSetting::new(&c.name, asked, Some(v.to_string()));
                let mut notes = Vec::new();
                if requested.is_some_and(|r| r != v) {
                    notes.push(format!(
                        "the driver clamped or rounded it (range {}..{} step {})",
                        c.minimum, c.maximum, c.step
                    ));
                }
                if c.has_flag(raw::V4L2_CTRL_FLAG_INACTIVE) {
                    notes.push("inactive: another control (an automatic mode) overrides it".into());
                }
                if !notes.is_empty() {
                    s = s.with_note(notes.join("; "));
                }
                Ok(s)
            }
            Err(e) if sys::is_gone(&e) => Err(self.io_error("VIDIOC_G_CTRL", &e)),
            Err(e) => Ok(DeviceSetting::new(&c.name, asked, None)
                .with_note(format!("{}: read-back failed: {e}", c.describe()))),
        }
    }

    /// Refreshes the cached flags (`inactive` changes when an automatic mode is switched).
    fn refresh_controls(&mut self) {
        match controls::enumerate(self.fd()) {
            Ok(list) if !list.is_empty() => self.controls = list,
            Ok(_) => {}
            Err(e) => debug!("{}: re-listing controls failed: {e}", self.device),
        }
    }

    fn start_stream(&mut self) -> Result<(), DeviceError> {
        if self.stream.is_some() {
            return Ok(());
        }
        match Stream::start(self.fd(), self.buffers) {
            Ok(s) => {
                info!(
                    "{}: streaming with {} mmap buffers",
                    self.device,
                    s.buffer_count()
                );
                self.stream = Some(s);
                self.sequence.restart();
                Ok(())
            }
            Err(e) => Err(self.stream_error(&e)),
        }
    }

    /// Where the exposure started on the rig clock, from a buffer's stamp and flags.
    fn exposure_start(&self, flags: u32, stamp_ns: Option<u64>) -> (u64, TimestampKind) {
        let clock_kind = flags & raw::V4L2_BUF_FLAG_TIMESTAMP_MASK;
        let eof = flags & raw::V4L2_BUF_FLAG_TSTAMP_SRC_MASK == raw::V4L2_BUF_FLAG_TSTAMP_SRC_EOF;
        if clock_kind == raw::V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC {
            if let Some(t) =
                stamp_ns.and_then(|ns| self.clock.from_host_ns(HostTime::Monotonic(ns)))
            {
                return if eof {
                    (
                        t.saturating_sub(self.frame_interval_ns),
                        TimestampKind::EndOfFrame,
                    )
                } else {
                    (t, TimestampKind::StartOfExposure)
                };
            }
        }
        (
            self.clock.now_ns().saturating_sub(self.frame_interval_ns),
            TimestampKind::HostReceive,
        )
    }
}

/// S_PARM with the asked frame interval (where the driver allows it), read back with G_PARM.
/// Returns the accepted interval in ns (0: none reported) and its setting record.
fn negotiate_frame_rate(
    fd: RawFd,
    device: &str,
    asked_hz: Option<f64>,
) -> Result<(u64, DeviceSetting), DeviceError> {
    let mut parm: raw::v4l2_streamparm = sys::zeroed();
    parm.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    let read = sys::g_parm(fd, &mut parm);
    let asked = asked_hz.map(fps_text);
    if let Err(e) = read {
        let s = DeviceSetting::new("frame_rate_hz", asked, None).with_note(format!(
            "the driver has no frame-rate setting and reports no frame interval (VIDIOC_G_PARM: \
             {e}); end-of-frame stamps are used as they are"
        ));
        return Ok((0, s));
    }
    // SAFETY: for VIDEO_CAPTURE the union holds `capture`.
    let settable = unsafe { parm.parm.capture.capability } & raw::V4L2_CAP_TIMEPERFRAME != 0;
    let mut note = None;
    if let Some(hz) = asked_hz {
        if settable {
            // Whole rates exactly (25 Hz as 1/25 s), others to 1/1000 Hz (12.5 Hz as
            // 1000/12500 s); the driver picks its nearest rate anyway.
            let (num, den) = if (hz - hz.round()).abs() < 1e-9 {
                (1, hz.round() as u32)
            } else {
                (1000, (hz * 1000.0).round() as u32)
            };
            let mut set: raw::v4l2_streamparm = sys::zeroed();
            set.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
            set.parm.capture.timeperframe.numerator = num;
            set.parm.capture.timeperframe.denominator = den.max(1);
            sys::s_parm(fd, &mut set).map_err(|e| {
                DeviceError::failed(device, format!("VIDIOC_S_PARM ({hz} Hz) failed: {e}"))
            })?;
            parm = sys::zeroed();
            parm.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
            sys::g_parm(fd, &mut parm)
                .map_err(|e| DeviceError::failed(device, format!("VIDIOC_G_PARM failed: {e}")))?;
        } else {
            note = Some(
                "the driver does not let the frame rate be set (no V4L2_CAP_TIMEPERFRAME)"
                    .to_string(),
            );
        }
    }
    // SAFETY: as above.
    let tpf = unsafe { parm.parm.capture.timeperframe };
    if tpf.numerator == 0 || tpf.denominator == 0 {
        let s = DeviceSetting::new("frame_rate_hz", asked, None).with_note(
            note.unwrap_or_else(|| "the driver reports no frame interval".into())
                + "; end-of-frame stamps are used as they are",
        );
        return Ok((0, s));
    }
    let interval_ns = u64::from(tpf.numerator) * 1_000_000_000 / u64::from(tpf.denominator);
    let fps = f64::from(tpf.denominator) / f64::from(tpf.numerator);
    let mut s = DeviceSetting::new("frame_rate_hz", asked, Some(fps_text(fps)));
    let mut notes: Vec<String> = note.into_iter().collect();
    notes.push(format!(
        "frame interval {}/{} s",
        tpf.numerator, tpf.denominator
    ));
    if asked_hz.is_some_and(|hz| (hz - fps).abs() > 1e-3 * hz) {
        notes.push("the driver chose the nearest rate it offers for this format and size".into());
    }
    s = s.with_note(notes.join("; "));
    Ok((interval_ns, s))
}

/// The `v4l2-ctl` names of the standard controls, for recording them when the device lacks
/// them.
fn standard_name(id: u32) -> &'static str {
    match id {
        CID_EXPOSURE_AUTO => "auto_exposure",
        CID_EXPOSURE_ABSOLUTE => "exposure_time_absolute",
        CID_AUTOGAIN => "gain_automatic",
        CID_GAIN => "gain",
        CID_AUTO_WHITE_BALANCE => "white_balance_automatic",
        _ => "control",
    }
}

fn missing(id: u32, what: &str) -> DeviceSetting {
    DeviceSetting::new(standard_name(id), None, None).with_note(format!(
        "the device has no such control (0x{id:08x}): {what}"
    ))
}

impl Camera for V4l2Camera {
    /// Most drivers stamp the end of the frame (or there is only the dequeue time), and the
    /// start is taken a whole frame interval before it: it may lie up to that much early.
    fn timestamp_uncertainty_ns(&self) -> u64 {
        self.frame_interval_ns
    }

    fn info(&self) -> CameraInfo {
        CameraInfo {
            name: format!("{} ({}, {})", self.card, self.path, self.driver),
            width: self.format.width,
            height: self.format.height,
            channels: self.format.layout.channels(),
            bit_depth: self.format.layout.bit_depth(),
        }
    }

    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError> {
        self.check_present()?;
        let range = self
            .control(CID_GAIN)
            .map(|c| format!(" (this device: gain {}..{})", c.minimum, c.maximum))
            .unwrap_or_else(|| " (this device has no gain control)".into());
        settings.check_device_units("V4L2", &self.path, &range)?;
        // (control id, value written or None for read-only records), in the order written;
        // read back in the same order once everything is written.
        let mut written: Vec<(u32, Option<i64>)> = Vec::new();
        let mut records: Vec<DeviceSetting> = Vec::new();

        // 1. Automatic modes off: they would change exposure, gain and colour between frames.
        for (id, value, what) in [
            (
                CID_EXPOSURE_AUTO,
                EXPOSURE_MANUAL,
                "no automatic exposure to turn off",
            ),
            (CID_AUTOGAIN, 0, "no automatic gain to turn off"),
            (
                CID_AUTO_WHITE_BALANCE,
                0,
                "no automatic white balance to turn off",
            ),
        ] {
            match self.control(id).cloned() {
                Some(c) => {
                    self.write_control(&c, value, &format!("rig.camera ({})", c.name))?;
                    written.push((id, Some(value)));
                }
                None => records.push(missing(id, what)),
            }
        }
        // Turning automatic modes off changes which controls are active.
        self.refresh_controls();

        // 2. Exposure, in 100 µs units, capped by the frame interval.
        let interval_us = self.frame_interval_ns as f64 / 1e3;
        let mut exposure_note = None;
        match self.control(CID_EXPOSURE_ABSOLUTE).cloned() {
            Some(c) => {
                let mut want_us = settings.exposure_us;
                if interval_us > 0.0 && want_us > interval_us {
                    exposure_note =
                        Some(format!("capped by the frame interval {interval_us:.0} µs"));
                    want_us = interval_us;
                }
                let units = ((want_us / 100.0).round() as i64).clamp(c.minimum.max(1), c.maximum);
                self.write_control(&c, units, "camera.exposure_us")?;
                written.push((CID_EXPOSURE_ABSOLUTE, Some(units)));
            }
            None => {
                let other = if self.control(CID_EXPOSURE).is_some() {
                    "; it has `exposure` (V4L2_CID_EXPOSURE, device units): set it with controls.exposure"
                } else {
                    ""
                };
                records.push(missing(
                    CID_EXPOSURE_ABSOLUTE,
                    &format!("the exposure cannot be set; each frame integrates for up to the frame interval, which exposure_us reports{other}"),
                ));
            }
        }
        // Gain: not written unless asked by name (device units), but always recorded.
        records.push(
            DeviceSetting::new("gain_db", Some(fps_text(settings.gain_db)), Some("0".into()))
                .with_note("V4L2 gain has device units, not dB: gain_db is reported as 0 and the raw `gain` is recorded beside it"),
        );

        // 3. The controls asked by name; cluster masters (flag `update`) first, so that e.g.
        // `gain_automatic=0` is in effect before `gain` is written.
        let mut asked: Vec<(Control, i64, String)> = Vec::new();
        for (key, &value) in &self.requested_controls {
            let Some(c) = controls::find(&self.controls, key).cloned() else {
                let names: Vec<&str> = self
                    .controls
                    .iter()
                    .filter(|c| controls::unsettable_reason(c, 0).is_none())
                    .map(|c| c.name.as_str())
                    .collect();
                return Err(DeviceError::Config {
                    setting: format!("rig.camera.controls.{key}"),
                    reason: format!(
                        "{} ({}) has no control `{key}`; it has: {}",
                        self.path,
                        self.card,
                        names.join(", ")
                    ),
                });
            };
            asked.push((c, value, key.clone()));
        }
        asked.sort_by_key(|(c, _, _)| !c.has_flag(raw::V4L2_CTRL_FLAG_UPDATE));
        for (c, value, key) in &asked {
            self.write_control(c, *value, &format!("rig.camera.controls.{key}"))?;
            if c.id == CID_EXPOSURE_AUTO && *value != EXPOSURE_MANUAL {
                warn!(
                    "{}: controls.{key} = {value} turns automatic exposure back on",
                    self.device
                );
            }
            written.retain(|(id, _)| *id != c.id);
            written.push((c.id, Some(*value)));
        }
        // Always record the gain in effect, asked or not.
        if self.control(CID_GAIN).is_some() && !written.iter().any(|(id, _)| *id == CID_GAIN) {
            written.push((CID_GAIN, None));
        } else if self.control(CID_GAIN).is_none() {
            records.push(missing(CID_GAIN, "the gain is the device's fixed one"));
        }

        // 4. Read everything back, after all writes.
        self.refresh_controls();
        let mut settings_out = self.open_settings.clone();
        let mut exposure_us = interval_us;
        for (id, value) in written {
            let Some(c) = self.control(id).cloned() else {
                continue;
            };
            let mut s = self.read_back(&c, value)?;
            if id == CID_EXPOSURE_ABSOLUTE {
                if let Some(v) = s.accepted.as_deref().and_then(|v| v.parse::<f64>().ok()) {
                    exposure_us = v * 100.0;
                }
                let note = format!(
                    "units of 100 µs; asked {} µs{}",
                    fps_text(settings.exposure_us),
                    exposure_note
                        .as_deref()
                        .map(|n| format!(", {n}"))
                        .unwrap_or_default()
                );
                s.note = Some(match s.note {
                    Some(n) => format!("{note}; {n}"),
                    None => note,
                });
            }
            if id == CID_EXPOSURE_AUTO && s.accepted.as_deref() != Some("1") {
                warn!(
                    "{}: automatic exposure is still on ({:?})",
                    self.device, s.accepted
                );
            }
            settings_out.push(s);
        }
        settings_out.extend(records);
        if self.control(CID_EXPOSURE_ABSOLUTE).is_none() {
            settings_out.push(
                DeviceSetting::new(
                    "exposure_us",
                    Some(fps_text(settings.exposure_us)),
                    Some(fps_text(exposure_us)),
                )
                .with_note("no exposure control: the frame interval is reported as the exposure"),
            );
        }
        self.exposure_us = exposure_us;
        Ok(AcceptedCameraSettings {
            exposure_us,
            gain_db: 0.0,
            settings: settings_out,
        })
    }

    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError> {
        self.check_present()?;
        let name = self.info().name;
        match mode {
            TriggerMode::Software => {
                return Err(unsupported_mode(
                    &name,
                    mode,
                    "V4L2 has no standard software trigger (a V4L2 camera streams on its own clock): use free-run, or wire the camera's trigger input to the serial trigger box and use an external trigger",
                ))
            }
            TriggerMode::External { line } => info!(
                "{}: external trigger on {line}: the camera must be set (with its own controls or tool) to expose on its trigger input; V4L2 cannot arm or check it, skinrig streams what the driver delivers",
                self.device
            ),
            TriggerMode::FreeRun => {}
        }
        if self.mode.as_ref() != Some(mode) && self.stream.is_some() {
            // A new mode starts a fresh stream: no frame from before the change is delivered.
            self.stream = None;
        }
        self.start_stream()?;
        self.mode = Some(mode.clone());
        Ok(())
    }

    fn software_trigger(&mut self) -> Result<(), DeviceError> {
        Err(unsupported_mode(
            &self.info().name,
            &TriggerMode::Software,
            "V4L2 has no standard software trigger",
        ))
    }

    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
        if let Some(e) = self.pending.take() {
            return Err(e);
        }
        self.check_present()?;
        if self.stream.is_none() {
            return Err(DeviceError::failed(
                &self.device,
                "not streaming: set_trigger_mode starts the stream",
            ));
        }
        let start = Instant::now();
        loop {
            let elapsed_ns = u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX);
            let remaining_ns = timeout_ns.saturating_sub(elapsed_ns);
            // Round up so a sub-millisecond remainder still waits rather than spins.
            let wait_ms = i32::try_from(remaining_ns.div_ceil(1_000_000)).unwrap_or(i32::MAX);
            let revents = match sys::poll_in(self.fd(), wait_ms) {
                Ok(Some(r)) => r,
                Ok(None) => {
                    if remaining_ns == 0 || start.elapsed().as_nanos() >= u128::from(timeout_ns) {
                        return Err(DeviceError::Timeout {
                            device: self.device.clone(),
                            what: "a frame".into(),
                            waited_ms: start.elapsed().as_secs_f64() * 1e3,
                        });
                    }
                    continue;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.io_error("poll", &e)),
            };
            let Some(stream) = self.stream.as_mut() else {
                return Err(DeviceError::failed(&self.device, "the stream is gone"));
            };
            let d = match stream.dequeue() {
                Ok(Some(d)) => d,
                Ok(None) => {
                    if revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
                        // An error flag with no buffer would make every poll return at once.
                        return Err(DeviceError::failed(
                            &self.device,
                            format!("poll() reports an error on the stream (revents 0x{revents:x}) and no buffer is ready"),
                        ));
                    }
                    continue;
                }
                Err(e) => {
                    let err = match e.error.raw_os_error() {
                        Some(libc::EIO) => DeviceError::failed(
                            &self.device,
                            format!("{e}: the driver reported a fatal streaming error"),
                        ),
                        _ => self.stream_error(&e),
                    };
                    return Err(err);
                }
            };
            let sequence = self.sequence.next(d.sequence);
            let needed = self.format.layout.frame_bytes(
                self.format.width,
                self.format.height,
                self.format.bytes_per_line,
            );
            let bad = if d.flags & raw::V4L2_BUF_FLAG_ERROR != 0 {
                self.stats.error_buffers += 1;
                Some(
                    "the driver flagged it V4L2_BUF_FLAG_ERROR (corrupt or incomplete)".to_string(),
                )
            } else if d.bytes_used < needed {
                self.stats.short_buffers += 1;
                Some(format!("{} bytes, the format needs {needed}", d.bytes_used))
            } else {
                None
            };
            // Copy out, then give the buffer back at once.
            let data = if bad.is_none() {
                stream.bytes(&d).to_vec()
            } else {
                Vec::new()
            };
            let requeued = stream.queue(d.index);
            if let Some(why) = bad {
                warn!(sequence, "{}: buffer discarded: {why}", self.device);
                if let Err(e) = requeued {
                    return Err(self.stream_error(&e));
                }
                continue;
            }
            if let Err(e) = requeued {
                // The frame in hand is good; the stream is one buffer short. Report it next.
                self.stats.requeue_failures += 1;
                let err = self.stream_error(&e);
                self.pending = Some(err);
            }
            let (exposure_start_ns, timestamp) = self.exposure_start(d.flags, d.timestamp_ns);
            let image = pixels::decode(
                &self.format.layout,
                self.format.width,
                self.format.height,
                self.format.bytes_per_line,
                &data,
            )
            .map_err(|why| DeviceError::failed(&self.device, format!("frame {sequence}: {why}")))?;
            self.stats.delivered += 1;
            debug!(
                sequence,
                exposure_start_ns,
                bytes = d.bytes_used,
                "v4l2 frame received"
            );
            return Ok(Frame {
                sequence,
                exposure_start_ns,
                exposure_us: self.exposure_us,
                timestamp,
                image,
            });
        }
    }

    fn stream_stats(&self) -> BTreeMap<String, u64> {
        BTreeMap::from([
            ("delivered".to_string(), self.stats.delivered),
            ("error_buffers".to_string(), self.stats.error_buffers),
            ("short_buffers".to_string(), self.stats.short_buffers),
            ("requeue_failures".to_string(), self.stats.requeue_failures),
        ])
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        // Stream's own Drop does STREAMOFF / munmap / REQBUFS 0 and logs what fails.
        self.stream = None;
        let s = self.stats;
        if s.delivered + s.error_buffers + s.short_buffers > 0 {
            info!(
                "{}: {} frames delivered, {} error buffers, {} short buffers discarded",
                self.device, s.delivered, s.error_buffers, s.short_buffers
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_unwraps_across_the_32_bit_wrap_and_restarts() {
        let mut u = SequenceUnwrapper::default();
        assert_eq!(u.next(u32::MAX - 1), u64::from(u32::MAX - 1));
        assert_eq!(u.next(u32::MAX), u64::from(u32::MAX));
        assert_eq!(u.next(0), 1 << 32);
        assert_eq!(u.next(2), (1 << 32) + 2);
        // A small step back is not a wrap (a re-delivered buffer).
        assert_eq!(u.next(1), (1 << 32) + 1);
        // A restarted stream counts on from the last frame delivered.
        u.restart();
        assert_eq!(u.next(0), (1 << 32) + 2);
        assert_eq!(u.next(1), (1 << 32) + 3);
    }

    #[test]
    fn a_restart_before_any_frame_starts_at_zero() {
        let mut u = SequenceUnwrapper::default();
        u.restart();
        assert_eq!(u.next(0), 0);
    }

    /// Why opening `device` fails ("" if it opens).
    fn open_error(device: &str) -> String {
        let cfg = CameraConfig {
            device: Some(device.into()),
            ..CameraConfig::default()
        };
        let clock: Arc<dyn Clock> = Arc::new(crate::rig::clock::SystemClock::new());
        V4l2Camera::open(&cfg, clock)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    }

    #[test]
    fn opening_a_missing_node_says_so() {
        let err = open_error("v4l2:/dev/video-skinrig-none");
        assert!(
            err.contains("/dev/video-skinrig-none") && err.contains("skinrig cameras"),
            "{err}"
        );
    }

    #[test]
    fn opening_a_non_v4l2_file_fails_cleanly() {
        let err = open_error("/dev/null");
        assert!(err.contains("not a V4L2 device"), "{err}");
    }

    #[test]
    fn frame_rates_print_without_trailing_zeros() {
        assert_eq!(fps_text(25.0), "25");
        assert_eq!(fps_text(12.5), "12.5");
        assert_eq!(fps_text(29.97), "29.97");
    }
}
