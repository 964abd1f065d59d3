//! GenICam cameras (GigE Vision, USB3 Vision) through Aravis (cargo feature `aravis`).
//!
//! Setup of a real camera (network, packet socket, udev, trigger wiring) is in
//! `docs/aravis.md`; this module is what skinrig does with the camera once it answers.
//!
//! Opening ([`AravisCamera::open`]): the camera is found in Aravis' device list by id, serial,
//! IP address or MAC (`[rig.camera] device`; none: the first listed), then `PixelFormat`,
//! `Width`/`Height` and each `controls` entry are set and read back. Pixel format and size are
//! only set here: GenICam cameras lock them (`TLParamsLocked`) while acquiring.
//!
//! Triggering ([`Camera::set_trigger_mode`]): every `TriggerSelector` is first turned off (an
//! `AcquisitionStart` trigger left on from another program would gate the stream), then
//! `FrameStart` gets `TriggerMode On` with `TriggerSource Software` or the named line
//! (`TriggerActivation RisingEdge` where the camera has it), or stays off for free-running;
//! `AcquisitionMode Continuous`; then the stream is created, `buffers` buffers are queued and
//! acquisition starts. Every feature is read back and recorded; a missing one is recorded as
//! missing, never assumed.
//!
//! Receiving ([`Camera::receive`]): a buffer whose status is not `Success` (missing packets,
//! frame-retention timeout, size mismatch, aborted), or whose frame id is 0 on GigE Vision, or
//! whose image is shorter than its format needs, is never returned: it is counted, given back
//! to the stream, and the wait goes on until the deadline. Its frame id is used up, so the
//! capture loop sees the gap as a lost frame. Frame ids: GigE Vision (GVSP 1) ids are 16 bits,
//! 1..=65535, and wrap from 65535 to 1; they are unwrapped into a monotonic `u64`
//! ([`FrameIdUnwrapper`]). A restarted stream continues the count.
//!
//! Timestamps: the camera's own timestamp is on the camera's clock, which the rig does not
//! know. Aravis stamps each buffer with the host's `CLOCK_REALTIME` when the frame's leader
//! packet arrives (`system_timestamp`); the leader is sent after the exposure ended and the
//! sensor began reading out. The exposure start is estimated as that stamp − exposure − a
//! margin for read-out and host latency ([`arrival_margin_ns`]), so that it errs early, never
//! late. Frames are marked [`TimestampKind::HostReceive`]. On a virtual rig clock (no host
//! time), the rig clock at receive is used instead.
//!
//! Pixels: Mono8/10/12/14/16 (10–16 bits in 16-bit little-endian containers) → 1 channel of raw
//! counts; RGB8 (and BGR8, reordered) → 3 channels; Bayer 8/10/12/16 → the raw mosaic as 1
//! channel, recorded as such. Packed formats (Mono12p, Mono12Packed, ...) and YUV are refused
//! by name when the camera is opened.
//!
//! Statistics: [`AravisCamera::statistics`] gives Aravis' stream counters (completed, failed,
//! underrun buffers; received, missing, resent packets; ...) and skinrig's own counts of frames
//! delivered and buffers discarded. They are logged when the camera is dropped.
//!
//! Aravis' `Aravis::initialize` may succeed once per process and its device list is global
//! state: both are behind one process-wide lock ([`list`] and [`AravisCamera::open`] take it).

use std::collections::BTreeMap;
use std::mem::ManuallyDrop;
use std::net::Ipv4Addr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use aravis::glib;
use aravis::glib::object::{Cast, ObjectExt};
use aravis::prelude::*;
use aravis::{
    AcquisitionMode, Aravis, Buffer, BufferPayloadType, BufferStatus, GvStream, GvStreamOption,
    GvStreamSocketBuffer, PixelFormat,
};
use serde::Serialize;
use tracing::{debug, info, warn};

use super::{
    unsupported_mode, AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, DeviceSetting,
    Frame, TimestampKind, TriggerMode,
};
use crate::image::Image;
use crate::rig::clock::{Clock, HostTime};
use crate::rig::{CameraConfig, DeviceError};

/// Longest single wait on the stream's output queue: a camera that went away (control lost) is
/// noticed within this, however long the caller's timeout.
const POLL_SLICE: Duration = Duration::from_millis(100);

/// Kernel receive buffer asked for the GigE Vision stream socket, at least. A 1 Gb/s camera
/// fills 4 MiB in about 33 ms: enough to ride out the receive thread being descheduled on a
/// busy host (with the kernel default of ~208 KiB, frames lost packets on a loaded machine).
const MIN_SOCKET_BUFFER_BYTES: usize = 4 << 20;

/// Host-side slack in the exposure-start estimate: scheduling of Aravis' receive thread and
/// the microsecond resolution of its stamp.
const HOST_LATENCY_MARGIN_NS: u64 = 1_000_000;

/// Link rate assumed for a GigE Vision camera that does not report `GevLinkSpeed`.
const DEFAULT_GIGE_LINK_MBPS: f64 = 1000.0;

/// Payload rate assumed for a USB3 Vision camera that does not report `DeviceLinkSpeed`: what
/// USB 3.0 (5 Gb/s line rate) sustains in practice.
const DEFAULT_USB3_BYTES_PER_S: f64 = 400e6;

// ---------------------------------------------------------------------------------------------
// Process-wide Aravis state
// ---------------------------------------------------------------------------------------------

/// Aravis' global state: the token `Aravis::initialize` hands out once per process, and the
/// lock that serialises every use of the global device list (listing and opening).
struct AravisState {
    /// `None` when something else in this process took the token first; skinrig's own uses
    /// are still serialised by the lock around this struct.
    _token: Option<Aravis>,
}

fn aravis_state() -> MutexGuard<'static, AravisState> {
    static STATE: OnceLock<Mutex<AravisState>> = OnceLock::new();
    let state = STATE.get_or_init(|| {
        let token = Aravis::initialize().ok();
        if token.is_none() {
            warn!("Aravis was initialised by someone else in this process; skinrig serialises only its own uses of Aravis' device list");
        }
        Mutex::new(AravisState { _token: token })
    });
    // A panic while the lock was held leaves nothing half-done that matters here (the device
    // list is rebuilt on every use), so a poisoned lock is taken as is.
    state
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The device-list functions of `libaravis` (`arvsystem.h`). The `aravis` crate's own
/// `get_device_list` builds each string with `CStr::from_ptr` without a NULL check (a USB3
/// camera without a serial-number descriptor gives NULL) and omits the serial number; these
/// are the same symbols, linked through `aravis-sys`.
mod ffi {
    use std::os::raw::{c_char, c_uint};

    extern "C" {
        pub fn arv_update_device_list();
        pub fn arv_get_n_devices() -> c_uint;
        pub fn arv_get_device_id(index: c_uint) -> *const c_char;
        pub fn arv_get_device_physical_id(index: c_uint) -> *const c_char;
        pub fn arv_get_device_vendor(index: c_uint) -> *const c_char;
        pub fn arv_get_device_model(index: c_uint) -> *const c_char;
        pub fn arv_get_device_serial_nbr(index: c_uint) -> *const c_char;
        pub fn arv_get_device_address(index: c_uint) -> *const c_char;
        pub fn arv_get_device_protocol(index: c_uint) -> *const c_char;
    }
}

/// One GenICam camera as Aravis lists it (`skinrig cameras`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct GenicamDevice {
    /// Aravis' device id (`Aravis-Fake-GV01`): what `[rig.camera] device` takes.
    pub id: String,
    pub vendor: String,
    pub model: String,
    pub serial: Option<String>,
    /// IP address (GigE Vision); Aravis reports `USB3` for USB3 Vision cameras.
    pub address: Option<String>,
    /// MAC address (GigE Vision) or USB GUID.
    pub physical_id: Option<String>,
    /// `GigEVision` or `USB3Vision`.
    pub protocol: String,
}

/// Every GenICam camera Aravis finds: GigE Vision by broadcast discovery on each interface
/// (about one second), USB3 Vision by enumeration.
pub fn list() -> Result<Vec<GenicamDevice>, DeviceError> {
    let _state = aravis_state();
    Ok(list_locked())
}

fn list_locked() -> Vec<GenicamDevice> {
    /// A C string owned by Aravis' device list, copied; NULL and empty are `None`.
    ///
    /// SAFETY (caller): `p` is NULL or a NUL-terminated string that stays valid during the call
    /// (the list is not updated while the state lock is held).
    unsafe fn text(p: *const std::os::raw::c_char) -> Option<String> {
        if p.is_null() {
            return None;
        }
        let s = std::ffi::CStr::from_ptr(p).to_string_lossy().into_owned();
        (!s.is_empty()).then_some(s)
    }
    // SAFETY: the caller holds the state lock, so no other skinrig thread updates the device
    // list while it is read; each getter returns NULL for an index out of range, and the
    // strings are copied before the lock is released.
    unsafe {
        ffi::arv_update_device_list();
        let n = ffi::arv_get_n_devices();
        (0..n)
            .map(|i| GenicamDevice {
                id: text(ffi::arv_get_device_id(i)).unwrap_or_default(),
                vendor: text(ffi::arv_get_device_vendor(i)).unwrap_or_default(),
                model: text(ffi::arv_get_device_model(i)).unwrap_or_default(),
                serial: text(ffi::arv_get_device_serial_nbr(i)),
                address: text(ffi::arv_get_device_address(i)),
                physical_id: text(ffi::arv_get_device_physical_id(i)),
                protocol: text(ffi::arv_get_device_protocol(i)).unwrap_or_default(),
            })
            .collect()
    }
}

impl GenicamDevice {
    /// Whether `[rig.camera] device = "wanted"` names this camera.
    fn matches(&self, wanted: &str) -> bool {
        let eq = |s: &Option<String>| s.as_deref().is_some_and(|s| s.eq_ignore_ascii_case(wanted));
        self.id == wanted || eq(&self.serial) || eq(&self.address) || eq(&self.physical_id)
    }

    fn describe(&self) -> String {
        format!(
            "{} ({} {}, {})",
            self.id,
            self.protocol,
            self.address.as_deref().unwrap_or("?"),
            self.serial.as_deref().unwrap_or("no serial"),
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Pixel formats
// ---------------------------------------------------------------------------------------------

/// How a GenICam pixel format becomes an [`Image`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelDecoding {
    /// The PFNC name (`Mono12`).
    pub name: &'static str,
    pub channels: usize,
    /// Significant bits of each sample.
    pub bit_depth: u32,
    /// Bytes per pixel in the buffer.
    pub bytes_per_pixel: usize,
    /// BGR order in the buffer (reordered to RGB).
    pub bgr: bool,
    /// The colour-filter mosaic, for raw Bayer formats (`RGGB` ...): stored undemosaiced.
    pub bayer: Option<&'static str>,
}

/// The decoding of `format`, or `None` where skinrig does not decode it.
pub fn pixel_decoding(format: PixelFormat) -> Option<PixelDecoding> {
    let d = |name, channels, bit_depth, bytes_per_pixel, bgr, bayer| PixelDecoding {
        name,
        channels,
        bit_depth,
        bytes_per_pixel,
        bgr,
        bayer,
    };
    Some(match format {
        PixelFormat::MONO_8 => d("Mono8", 1, 8, 1, false, None),
        PixelFormat::MONO_10 => d("Mono10", 1, 10, 2, false, None),
        PixelFormat::MONO_12 => d("Mono12", 1, 12, 2, false, None),
        PixelFormat::MONO_14 => d("Mono14", 1, 14, 2, false, None),
        PixelFormat::MONO_16 => d("Mono16", 1, 16, 2, false, None),
        PixelFormat::RGB_8_PACKED => d("RGB8", 3, 8, 3, false, None),
        PixelFormat::BGR_8_PACKED => d("BGR8", 3, 8, 3, true, None),
        PixelFormat::BAYER_RG_8 => d("BayerRG8", 1, 8, 1, false, Some("RGGB")),
        PixelFormat::BAYER_GR_8 => d("BayerGR8", 1, 8, 1, false, Some("GRBG")),
        PixelFormat::BAYER_GB_8 => d("BayerGB8", 1, 8, 1, false, Some("GBRG")),
        PixelFormat::BAYER_BG_8 => d("BayerBG8", 1, 8, 1, false, Some("BGGR")),
        PixelFormat::BAYER_RG_10 => d("BayerRG10", 1, 10, 2, false, Some("RGGB")),
        PixelFormat::BAYER_GR_10 => d("BayerGR10", 1, 10, 2, false, Some("GRBG")),
        PixelFormat::BAYER_GB_10 => d("BayerGB10", 1, 10, 2, false, Some("GBRG")),
        PixelFormat::BAYER_BG_10 => d("BayerBG10", 1, 10, 2, false, Some("BGGR")),
        PixelFormat::BAYER_RG_12 => d("BayerRG12", 1, 12, 2, false, Some("RGGB")),
        PixelFormat::BAYER_GR_12 => d("BayerGR12", 1, 12, 2, false, Some("GRBG")),
        PixelFormat::BAYER_GB_12 => d("BayerGB12", 1, 12, 2, false, Some("GBRG")),
        PixelFormat::BAYER_BG_12 => d("BayerBG12", 1, 12, 2, false, Some("BGGR")),
        PixelFormat::BAYER_RG_16 => d("BayerRG16", 1, 16, 2, false, Some("RGGB")),
        PixelFormat::BAYER_GR_16 => d("BayerGR16", 1, 16, 2, false, Some("GRBG")),
        PixelFormat::BAYER_GB_16 => d("BayerGB16", 1, 16, 2, false, Some("GBRG")),
        PixelFormat::BAYER_BG_16 => d("BayerBG16", 1, 16, 2, false, Some("BGGR")),
        _ => return None,
    })
}

/// The pixel formats skinrig decodes, for error messages.
const DECODED_FORMATS: &str = "Mono8, Mono10, Mono12, Mono14, Mono16 (unpacked), RGB8, BGR8, \
                               Bayer{RG,GR,GB,BG}{8,10,12,16} (unpacked, kept as the raw mosaic)";

/// Decodes one image: `width`×`height` pixels, each line followed by `line_padding_bytes`
/// (GenICam `PaddingX`). Samples are the raw counts, unscaled; 16-bit containers are little
/// endian (PFNC).
pub fn decode_image(
    d: &PixelDecoding,
    width: usize,
    height: usize,
    line_padding_bytes: usize,
    data: &[u8],
) -> Result<Image, String> {
    let line_bytes = width
        .checked_mul(d.bytes_per_pixel)
        .ok_or("image width overflows")?;
    let stride = line_bytes
        .checked_add(line_padding_bytes)
        .ok_or("image stride overflows")?;
    // The last line need not carry its padding.
    let needed = match height {
        0 => 0,
        h => stride
            .checked_mul(h - 1)
            .and_then(|b| b.checked_add(line_bytes))
            .ok_or("image size overflows")?,
    };
    if data.len() < needed {
        return Err(format!(
            "{} {width}x{height} needs {needed} bytes, the buffer holds {}",
            d.name,
            data.len()
        ));
    }
    let mut out = Vec::with_capacity(width * height * d.channels);
    for y in 0..height {
        let line = &data[y * stride..y * stride + line_bytes];
        match (d.bytes_per_pixel, d.channels) {
            (1, 1) => out.extend(line.iter().map(|&v| f32::from(v))),
            (2, 1) => out.extend(
                line.chunks_exact(2)
                    .map(|b| f32::from(u16::from_le_bytes([b[0], b[1]]))),
            ),
            (3, 3) => {
                for px in line.chunks_exact(3) {
                    let (r, g, b) = if d.bgr {
                        (px[2], px[1], px[0])
                    } else {
                        (px[0], px[1], px[2])
                    };
                    out.extend([f32::from(r), f32::from(g), f32::from(b)]);
                }
            }
            _ => return Err(format!("{}: no decoder for this layout", d.name)),
        }
    }
    Image::from_vec(width, height, d.channels, out).map_err(|e| e.to_string())
}

// ---------------------------------------------------------------------------------------------
// Frame ids and timestamps
// ---------------------------------------------------------------------------------------------

/// Turns the camera's frame ids into a monotonic counter.
///
/// GigE Vision (GVSP 1) frame ids are 16 bits and skip 0: 1, 2, ..., 65535, 1, 2, ... Each id
/// is placed at the nearest position on that ring from the newest id seen (forward up to half
/// the ring, else backward: a re-delivered or late buffer, which the capture loop treats as a
/// repeat). Wide ids (USB3 Vision, GVSP 2 extended ids) are taken as they come. After a stream
/// restart ([`FrameIdUnwrapper::resync`]) the camera may start again from 1: the first frame
/// continues the count.
#[derive(Debug, Clone, Default)]
pub struct FrameIdUnwrapper {
    wide: bool,
    /// Newest raw id and its unwrapped value.
    last: Option<(u64, u64)>,
    resync: bool,
}

/// Number of valid GVSP 1 frame ids (1..=65535).
const GVSP16_IDS: u64 = 65_535;

impl FrameIdUnwrapper {
    /// `wide`: ids are 64 bits (no wrap to handle).
    pub fn new(wide: bool) -> Self {
        Self {
            wide,
            last: None,
            resync: false,
        }
    }

    /// The next frame is the first of a new acquisition.
    pub fn resync(&mut self) {
        self.resync = true;
    }

    pub fn unwrap_id(&mut self, raw: u64) -> u64 {
        if !self.wide && raw > GVSP16_IDS {
            warn!(
                raw,
                "frame id above 16 bits: taking this camera's frame ids as 64-bit"
            );
            self.wide = true;
        }
        let Some((last_raw, last)) = self.last else {
            self.last = Some((raw, raw));
            return raw;
        };
        if std::mem::take(&mut self.resync) {
            let next = last.saturating_add(1);
            self.last = Some((raw, next));
            return next;
        }
        let next = if self.wide {
            if raw >= last_raw {
                last.saturating_add(raw - last_raw)
            } else {
                last.saturating_sub(last_raw - raw)
            }
        } else {
            // Positions 0..65535 on the ring of valid ids.
            let (p, q) = (
                raw.wrapping_sub(1) % GVSP16_IDS,
                last_raw.wrapping_sub(1) % GVSP16_IDS,
            );
            let forward = (p + GVSP16_IDS - q) % GVSP16_IDS;
            if forward <= GVSP16_IDS / 2 {
                last.saturating_add(forward)
            } else {
                last.saturating_sub(GVSP16_IDS - forward)
            }
        };
        if next > last {
            self.last = Some((raw, next));
        }
        next
    }
}

/// The read-out and host latency allowed between the end of an exposure and the arrival of
/// its frame's leader: one frame's transfer at the link rate (a camera reads its sensor out
/// no faster than it can send it, and many buffer the whole frame first) plus
/// a fixed host margin (`HOST_LATENCY_MARGIN_NS`).
pub fn arrival_margin_ns(payload_bytes: usize, link_bytes_per_s: f64) -> u64 {
    let transfer_ns = if link_bytes_per_s.is_finite() && link_bytes_per_s > 0.0 {
        (payload_bytes as f64 / link_bytes_per_s * 1e9).min(10e9) as u64
    } else {
        0
    };
    transfer_ns.saturating_add(HOST_LATENCY_MARGIN_NS)
}

/// Exposure start from the arrival of the frame on the rig clock: arrival − exposure − margin
/// (never later than the true start, within the margin's assumptions).
pub fn exposure_start_estimate_ns(arrival_ns: u64, exposure_us: f64, margin_ns: u64) -> u64 {
    let exposure_ns = if exposure_us.is_finite() && exposure_us > 0.0 {
        (exposure_us * 1e3).min(u64::MAX as f64) as u64
    } else {
        0
    };
    arrival_ns
        .saturating_sub(exposure_ns)
        .saturating_sub(margin_ns)
}

fn realtime_now_ns() -> Option<u64> {
    let d = SystemTime::now().duration_since(UNIX_EPOCH).ok()?;
    u64::try_from(d.as_nanos()).ok()
}

// ---------------------------------------------------------------------------------------------
// Statistics
// ---------------------------------------------------------------------------------------------

/// Stream counters: Aravis' (summed over every stream this camera created) and skinrig's.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct StreamStats {
    /// Buffers Aravis completed (`n_completed_buffers`).
    pub completed_buffers: u64,
    /// Buffers Aravis gave back unfinished (`n_failures`: missing packets, timeouts, ...).
    pub failed_buffers: u64,
    /// Frames that found no free buffer (`n_underruns`): the host did not keep up.
    pub underruns: u64,
    pub received_packets: u64,
    pub missing_packets: u64,
    pub resend_requests: u64,
    pub resent_packets: u64,
    /// Frames [`Camera::receive`] returned.
    pub delivered_frames: u64,
    /// Buffers [`Camera::receive`] discarded, by reason (`Timeout`, `MissingPackets`, ...).
    pub discarded_buffers: BTreeMap<String, u64>,
    /// Every counter the stream reports, by Aravis' name (`n_missing_frames`, ...).
    pub aravis: BTreeMap<String, u64>,
}

impl StreamStats {
    fn from_counters(aravis: BTreeMap<String, u64>) -> Self {
        let get = |k: &str| aravis.get(k).copied().unwrap_or(0);
        Self {
            completed_buffers: get("n_completed_buffers"),
            failed_buffers: get("n_failures"),
            underruns: get("n_underruns"),
            received_packets: get("n_received_packets"),
            missing_packets: get("n_missing_packets"),
            resend_requests: get("n_resend_requests"),
            resent_packets: get("n_resent_packets"),
            delivered_frames: 0,
            discarded_buffers: BTreeMap::new(),
            aravis,
        }
    }

    /// All buffers discarded, whatever the reason.
    pub fn discarded_total(&self) -> u64 {
        self.discarded_buffers.values().sum()
    }
}

impl std::fmt::Display for StreamStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} frames delivered, {} buffers discarded; Aravis: {} completed, {} failed, {} \
             underruns; packets {} received, {} missing, {} resend requests, {} resent",
            self.delivered_frames,
            self.discarded_total(),
            self.completed_buffers,
            self.failed_buffers,
            self.underruns,
            self.received_packets,
            self.missing_packets,
            self.resend_requests,
            self.resent_packets
        )?;
        if !self.discarded_buffers.is_empty() {
            let by: Vec<String> = self
                .discarded_buffers
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            write!(f, " (discarded: {})", by.join(", "))?;
        }
        Ok(())
    }
}

fn stream_counters(stream: &aravis::Stream) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for i in 0..stream.n_infos() {
        if stream.info_type(i) != glib::Type::U64 {
            continue;
        }
        if let Some(name) = stream.info_name(i) {
            out.insert(name.to_string(), stream.info_uint64(i));
        }
    }
    out
}

fn add_counters(into: &mut BTreeMap<String, u64>, from: &BTreeMap<String, u64>) {
    for (k, v) in from {
        let e = into.entry(k.clone()).or_insert(0);
        *e = e.saturating_add(*v);
    }
}

// ---------------------------------------------------------------------------------------------
// The camera
// ---------------------------------------------------------------------------------------------

/// Why a popped buffer was not a frame.
enum Rejected {
    /// Counted and given back to the stream; the wait goes on.
    Discard { reason: String, detail: String },
    /// Not transient (a pixel format skinrig cannot decode): the call fails.
    Fail(DeviceError),
}

/// A GenICam camera through Aravis.
pub struct AravisCamera {
    /// Taken out only in `drop` (a dead camera is released on a thread of its own).
    camera: ManuallyDrop<aravis::Camera>,
    device: Option<aravis::Device>,
    control_lost_handler: Option<glib::SignalHandlerId>,
    /// Set from Aravis' thread when the camera stops answering (`control-lost`).
    control_lost: Arc<AtomicBool>,
    /// A control command timed out: the camera is probably gone; Drop does not wait on more.
    unreachable: bool,
    stream: Option<aravis::Stream>,
    clock: Arc<dyn Clock>,
    /// The rig clock maps host time (a [`crate::rig::SystemClock`]); false: virtual.
    clock_is_host: bool,
    /// `id (protocol address)`, for logs and errors.
    name: String,
    listed: GenicamDevice,
    is_gv: bool,
    config: CameraConfig,
    info: CameraInfo,
    decoding: PixelDecoding,
    exposure_us: f64,
    gain_db: f64,
    mode: Option<TriggerMode>,
    ids: FrameIdUnwrapper,
    margin_ns: u64,
    /// What open, set_trigger_mode and configure set and read back.
    open_settings: Vec<DeviceSetting>,
    trigger_settings: Vec<DeviceSetting>,
    control_settings: Vec<DeviceSetting>,
    /// Counters of the streams already dropped.
    past_counters: BTreeMap<String, u64>,
    delivered: u64,
    discarded: BTreeMap<String, u64>,
}

fn msg(e: &glib::Error) -> String {
    e.message().to_string()
}

fn strings(v: Result<Vec<glib::GString>, glib::Error>) -> Vec<String> {
    v.map(|v| v.iter().map(|s| s.to_string()).collect())
        .unwrap_or_default()
}

fn fmt_f64(v: f64) -> String {
    format!("{v}")
}

/// Whether the camera's read-back equals the request, allowing for float noise.
fn same(requested: f64, accepted: f64) -> bool {
    (requested - accepted).abs() <= 1e-9 * requested.abs().max(1.0)
}

impl AravisCamera {
    /// Finds and opens the camera `settings` names, and sets and reads back its pixel format,
    /// size, packet size and `controls`.
    pub fn open(settings: &CameraConfig, clock: Arc<dyn Clock>) -> Result<Self, DeviceError> {
        let (listed, camera) = {
            let _state = aravis_state();
            let devices = list_locked();
            let listed = match settings.device.as_deref() {
                Some(wanted) => match devices.iter().find(|d| d.matches(wanted)) {
                    Some(d) => d.clone(),
                    // Aravis opens a GigE Vision camera by IP address even where broadcast
                    // discovery does not reach it (another subnet).
                    None if wanted.parse::<Ipv4Addr>().is_ok() => GenicamDevice {
                        id: wanted.to_string(),
                        vendor: String::new(),
                        model: String::new(),
                        serial: None,
                        address: Some(wanted.to_string()),
                        physical_id: None,
                        protocol: "GigEVision".into(),
                    },
                    None => {
                        return Err(DeviceError::failed(
                            format!("Aravis camera {wanted}"),
                            format!(
                                "no GenICam camera has this id, serial, IP or MAC address; {}",
                                found_list(&devices)
                            ),
                        ))
                    }
                },
                None => devices
                    .first()
                    .cloned()
                    .ok_or_else(|| DeviceError::failed("Aravis camera", found_list(&devices)))?,
            };
            let t0 = Instant::now();
            let camera = aravis::Camera::new(Some(&listed.id)).map_err(|e| {
                let device = format!("Aravis camera {}", listed.describe());
                match e.kind::<aravis::DeviceError>() {
                    Some(aravis::DeviceError::Timeout) => DeviceError::Timeout {
                        device,
                        what: format!("the camera to answer ({})", msg(&e)),
                        waited_ms: t0.elapsed().as_secs_f64() * 1e3,
                    },
                    _ => DeviceError::failed(device, format!("cannot open it: {}", msg(&e))),
                }
            })?;
            (listed, camera)
        };
        let is_gv = camera.is_gv_device();
        let name = format!(
            "{} ({} {})",
            listed.id,
            if is_gv { "GigE Vision" } else { "USB3 Vision" },
            listed.address.as_deref().unwrap_or("?")
        );
        let control_lost = Arc::new(AtomicBool::new(false));
        let device = camera.device();
        let control_lost_handler = device.as_ref().map(|d| {
            let flag = control_lost.clone();
            // Runs on Aravis' heartbeat (GigE) or USB thread: only sets a flag.
            d.connect_control_lost(move |_| flag.store(true, Ordering::SeqCst))
        });
        let clock_is_host = realtime_now_ns()
            .and_then(|now| clock.from_host_ns(HostTime::Realtime(now)))
            .is_some();
        let mut cam = Self {
            camera: ManuallyDrop::new(camera),
            device,
            control_lost_handler,
            control_lost,
            unreachable: false,
            stream: None,
            clock,
            clock_is_host,
            name,
            listed,
            is_gv,
            config: settings.clone(),
            info: CameraInfo {
                name: String::new(),
                width: 0,
                height: 0,
                channels: 1,
                bit_depth: 8,
            },
            decoding: PixelDecoding {
                name: "Mono8",
                channels: 1,
                bit_depth: 8,
                bytes_per_pixel: 1,
                bgr: false,
                bayer: None,
            },
            exposure_us: 0.0,
            gain_db: 0.0,
            mode: None,
            ids: FrameIdUnwrapper::new(!is_gv),
            margin_ns: HOST_LATENCY_MARGIN_NS,
            open_settings: Vec::new(),
            trigger_settings: Vec::new(),
            control_settings: Vec::new(),
            past_counters: BTreeMap::new(),
            delivered: 0,
            discarded: BTreeMap::new(),
        };
        cam.apply_open_settings()?;
        info!(camera = %cam.name, width = cam.info.width, height = cam.info.height,
              format = cam.decoding.name, "opened Aravis camera");
        Ok(cam)
    }

    fn available(&self, feature: &str) -> bool {
        self.camera.is_feature_available(feature).unwrap_or(false)
    }

    fn entries(&self, feature: &str) -> Vec<String> {
        strings(self.camera.dup_available_enumerations_as_strings(feature))
    }

    fn failed(&self, reason: impl Into<String>) -> DeviceError {
        DeviceError::failed(self.name.clone(), reason)
    }

    /// A control-channel (GVCP / USB3 control) error: a timeout or a lost camera is the
    /// device's, not the setting's.
    fn control_error(&mut self, what: &str, e: &glib::Error, started: Instant) -> DeviceError {
        if self.control_lost.load(Ordering::SeqCst) {
            self.unreachable = true;
            return DeviceError::Disconnected {
                device: self.name.clone(),
                reason: format!(
                    "the camera stopped answering its control channel ({what}: {})",
                    msg(e)
                ),
            };
        }
        match e.kind::<aravis::DeviceError>() {
            Some(aravis::DeviceError::Timeout) => {
                self.unreachable = true;
                DeviceError::Timeout {
                    device: self.name.clone(),
                    what: format!("the camera to acknowledge {what} ({})", msg(e)),
                    waited_ms: started.elapsed().as_secs_f64() * 1e3,
                }
            }
            Some(aravis::DeviceError::NotConnected) | Some(aravis::DeviceError::TransferError) => {
                self.unreachable = true;
                DeviceError::Disconnected {
                    device: self.name.clone(),
                    reason: format!("{what}: {}", msg(e)),
                }
            }
            _ => self.failed(format!("{what}: {}", msg(e))),
        }
    }

    /// Sets an enumeration feature to `value` (checked against its entries) and records the
    /// read-back.
    fn set_enum(
        &mut self,
        feature: &str,
        value: &str,
        setting: &str,
    ) -> Result<DeviceSetting, DeviceError> {
        let entries = self.entries(feature);
        if !entries.is_empty() && !entries.iter().any(|e| e == value) {
            return Err(DeviceError::Config {
                setting: setting.into(),
                reason: format!(
                    "{}: {feature} has no entry {value:?} (the camera offers: {})",
                    self.name,
                    entries.join(", ")
                ),
            });
        }
        let t0 = Instant::now();
        if let Err(e) = self.camera.set_string(feature, value) {
            return Err(self.control_error(&format!("{feature} = {value}"), &e, t0));
        }
        let read = self.camera.string(feature).ok().map(|s| s.to_string());
        let mut s = DeviceSetting::new(feature, Some(value.into()), read.clone());
        if read.as_deref() != Some(value) {
            s = s.with_note("the camera reads back another value");
        }
        Ok(s)
    }

    fn apply_open_settings(&mut self) -> Result<(), DeviceError> {
        let mut out = vec![DeviceSetting::new(
            "device",
            self.config.device.clone(),
            Some(self.listed.describe()),
        )];
        if let Ok(v) = self.camera.vendor_name() {
            out.push(DeviceSetting::new(
                "DeviceVendorName",
                None,
                Some(v.to_string()),
            ));
        }
        if let Ok(v) = self.camera.model_name() {
            out.push(DeviceSetting::new(
                "DeviceModelName",
                None,
                Some(v.to_string()),
            ));
        }
        if let Ok(v) = self.camera.device_serial_number() {
            out.push(DeviceSetting::new(
                "DeviceSerialNumber",
                None,
                Some(v.to_string()),
            ));
        }

        // Pixel format.
        if let Some(pf) = self.config.pixel_format.clone() {
            let s = self.set_enum("PixelFormat", &pf, "rig.camera.pixel_format")?;
            out.push(s);
        }
        let format = self
            .camera
            .pixel_format()
            .map_err(|e| self.failed(format!("PixelFormat: {}", msg(&e))))?;
        let format_name = self
            .camera
            .pixel_format_as_string()
            .map(|s| s.to_string())
            .unwrap_or_else(|_| format!("0x{:08x}", format.raw()));
        let Some(decoding) = pixel_decoding(format) else {
            let offered = strings(self.camera.dup_available_pixel_formats_as_strings());
            return Err(DeviceError::Config {
                setting: "rig.camera.pixel_format".into(),
                reason: format!(
                    "{}: pixel format {format_name} (0x{:08x}) is not one skinrig decodes ({DECODED_FORMATS}); \
                     the camera offers: {}",
                    self.name,
                    format.raw(),
                    offered.join(", ")
                ),
            });
        };
        self.decoding = decoding;
        if self.config.pixel_format.is_none() {
            out.push(
                DeviceSetting::new("PixelFormat", None, Some(format_name.clone()))
                    .with_note("left as the camera was set"),
            );
        }
        let mut conv = DeviceSetting::new(
            "pixel_conversion",
            None,
            Some(format!(
                "{} channel(s) f32 of raw {}-bit counts, unscaled",
                decoding.channels, decoding.bit_depth
            )),
        );
        if let Some(cfa) = decoding.bayer {
            conv = conv.with_note(format!(
                "raw Bayer mosaic ({cfa}), stored as 1 channel, not demosaiced"
            ));
        } else if decoding.bgr {
            conv = conv.with_note("BGR reordered to RGB");
        }
        out.push(conv);

        // Size.
        if self.config.width.is_some() || self.config.height.is_some() {
            let (x, y, w, h) = self
                .camera
                .region()
                .map_err(|e| self.failed(format!("region: {}", msg(&e))))?;
            let want_w = self
                .config
                .width
                .map_or(w, |v| i32::try_from(v).unwrap_or(i32::MAX));
            let want_h = self
                .config
                .height
                .map_or(h, |v| i32::try_from(v).unwrap_or(i32::MAX));
            for (key, want, bounds) in [
                ("width", want_w, self.camera.width_bounds()),
                ("height", want_h, self.camera.height_bounds()),
            ] {
                if let Ok((lo, hi)) = bounds {
                    if want < lo || want > hi {
                        return Err(DeviceError::Config {
                            setting: format!("rig.camera.{key}"),
                            reason: format!(
                                "{}: {key} {want} is outside the camera's {lo}..={hi}",
                                self.name
                            ),
                        });
                    }
                }
            }
            let t0 = Instant::now();
            if let Err(e) = self.camera.set_region(x, y, want_w, want_h) {
                return Err(self.control_error("Width/Height", &e, t0));
            }
        }
        let (_, _, w, h) = self
            .camera
            .region()
            .map_err(|e| self.failed(format!("region: {}", msg(&e))))?;
        for (feature, req, got) in [
            ("Width", self.config.width, w),
            ("Height", self.config.height, h),
        ] {
            let mut s =
                DeviceSetting::new(feature, req.map(|v| v.to_string()), Some(got.to_string()));
            if req.is_some_and(|r| i64::from(r) != i64::from(got)) {
                s = s.with_note("the camera rounded it to its increment");
            }
            out.push(s);
        }

        // Packet size (GigE Vision only).
        if self.is_gv {
            if let Some(p) = self.config.packet_size {
                let t0 = Instant::now();
                if let Err(e) = self
                    .camera
                    .gv_set_packet_size(i32::try_from(p).unwrap_or(i32::MAX))
                {
                    return Err(self.control_error("GevSCPSPacketSize", &e, t0));
                }
            }
        } else if self.config.packet_size.is_some() {
            out.push(
                DeviceSetting::new(
                    "GevSCPSPacketSize",
                    self.config.packet_size.map(|p| p.to_string()),
                    None,
                )
                .with_note("not a GigE Vision camera: packet_size does not apply"),
            );
        }

        // Controls, after the standard settings so they can refine them (OffsetX, ...).
        let controls: Vec<(String, i64)> = self
            .config
            .controls
            .iter()
            .map(|(k, v)| (k.clone(), *v))
            .collect();
        for (name, value) in controls {
            if !self.available(&name) {
                return Err(DeviceError::Config {
                    setting: format!("rig.camera.controls.{name}"),
                    reason: format!(
                        "{}: the camera has no (available) feature {name}",
                        self.name
                    ),
                });
            }
            let t0 = Instant::now();
            if let Err(e) = self.camera.set_integer(&name, value) {
                if e.kind::<aravis::DeviceError>().is_some() {
                    return Err(self.control_error(&name, &e, t0));
                }
                return Err(DeviceError::Config {
                    setting: format!("rig.camera.controls.{name}"),
                    reason: format!("{}: {name} = {value} refused: {}", self.name, msg(&e)),
                });
            }
            let read = self.camera.integer(&name).ok();
            let mut s =
                DeviceSetting::new(&name, Some(value.to_string()), read.map(|v| v.to_string()));
            match read {
                None => s = s.with_note("set, but the camera would not read it back"),
                Some(r) if r != value => s = s.with_note("the camera reads back another value"),
                _ => {}
            }
            out.push(s);
        }

        // Read back the size and format once more: controls may have changed them.
        let (_, _, w, h) = self
            .camera
            .region()
            .map_err(|e| self.failed(format!("region: {}", msg(&e))))?;
        if let Ok(format) = self.camera.pixel_format() {
            if let Some(d) = pixel_decoding(format) {
                self.decoding = d;
            }
        }
        self.info = CameraInfo {
            name: self.name.clone(),
            width: usize::try_from(w).unwrap_or(0),
            height: usize::try_from(h).unwrap_or(0),
            channels: self.decoding.channels,
            bit_depth: self.decoding.bit_depth,
        };
        self.exposure_us = self.camera.exposure_time().unwrap_or(0.0);
        self.gain_db = self.camera.gain().unwrap_or(0.0);
        self.open_settings = out;
        Ok(())
    }

    /// Every setting recorded so far (open, trigger, exposure and gain) and the stream
    /// statistics now: what a report prints.
    pub fn report(&self) -> Vec<DeviceSetting> {
        let mut out = self.open_settings.clone();
        out.extend(self.trigger_settings.iter().cloned());
        out.extend(self.control_settings.iter().cloned());
        out.push(DeviceSetting::new(
            "stream_statistics",
            None,
            Some(self.statistics().to_string()),
        ));
        out
    }

    /// Stream counters so far (all streams this camera created).
    pub fn statistics(&self) -> StreamStats {
        let mut counters = self.past_counters.clone();
        if let Some(stream) = &self.stream {
            add_counters(&mut counters, &stream_counters(stream));
        }
        let mut s = StreamStats::from_counters(counters);
        s.delivered_frames = self.delivered;
        s.discarded_buffers = self.discarded.clone();
        s
    }

    /// What is subtracted besides the exposure to estimate a frame's exposure start from its
    /// arrival ([`arrival_margin_ns`] of the current payload and link).
    pub fn timestamp_margin_ns(&self) -> u64 {
        self.margin_ns
    }

    /// The trigger mode the camera is in, once [`Camera::set_trigger_mode`] succeeded.
    pub fn trigger_mode(&self) -> Option<&TriggerMode> {
        self.mode.as_ref()
    }

    /// Stops acquisition and drops the stream (its counters are kept).
    fn stop_stream(&mut self) {
        let Some(stream) = self.stream.take() else {
            return;
        };
        if !self.unreachable && !self.control_lost.load(Ordering::SeqCst) {
            if let Err(e) = self.camera.stop_acquisition() {
                warn!(camera = %self.name, error = %msg(&e), "AcquisitionStop failed");
            }
        }
        add_counters(&mut self.past_counters, &stream_counters(&stream));
        // Dropping the last reference stops Aravis' receive thread and frees the buffers.
        drop(stream);
        self.ids.resync();
    }

    fn apply_trigger(&mut self, mode: &TriggerMode) -> Result<Vec<DeviceSetting>, DeviceError> {
        let mut out = Vec::new();
        let setting = format!("rig.trigger ({mode})");
        let triggered = !matches!(mode, TriggerMode::FreeRun);
        if !self.available("TriggerMode") {
            if triggered {
                return Err(unsupported_mode(
                    &self.name,
                    mode,
                    "it has no TriggerMode feature",
                ));
            }
            out.push(
                DeviceSetting::new("TriggerMode", Some("Off".into()), None)
                    .with_note("the camera has no TriggerMode feature: it free-runs"),
            );
        } else {
            if self.available("TriggerSelector") {
                let selectors = self.entries("TriggerSelector");
                // Every trigger off first: one left on (AcquisitionStart, FrameBurstStart) by
                // another program would hold back the frames.
                for sel in &selectors {
                    let t0 = Instant::now();
                    if let Err(e) = self.camera.set_string("TriggerSelector", sel) {
                        return Err(self.control_error(
                            &format!("TriggerSelector = {sel}"),
                            &e,
                            t0,
                        ));
                    }
                    if let Err(e) = self.camera.set_string("TriggerMode", "Off") {
                        if e.kind::<aravis::DeviceError>().is_some() {
                            return Err(self.control_error(
                                &format!("TriggerMode = Off ({sel})"),
                                &e,
                                t0,
                            ));
                        }
                        warn!(camera = %self.name, selector = %sel, error = %msg(&e), "cannot turn this trigger off");
                    }
                }
                if selectors.iter().any(|s| s == "FrameStart") {
                    out.push(self.set_enum("TriggerSelector", "FrameStart", &setting)?);
                } else if triggered {
                    return Err(unsupported_mode(
                        &self.name,
                        mode,
                        &format!(
                            "it has no FrameStart trigger (TriggerSelector offers: {})",
                            selectors.join(", ")
                        ),
                    ));
                } else {
                    out.push(
                        DeviceSetting::new("TriggerSelector", Some("FrameStart".into()), None)
                            .with_note(format!(
                                "no FrameStart entry; every trigger ({}) was turned off",
                                selectors.join(", ")
                            )),
                    );
                }
            } else {
                out.push(
                    DeviceSetting::new("TriggerSelector", Some("FrameStart".into()), None)
                        .with_note(
                            "the camera has no TriggerSelector: TriggerMode is its only trigger",
                        ),
                );
            }
            match mode {
                TriggerMode::FreeRun => {
                    out.push(self.set_enum("TriggerMode", "Off", &setting)?);
                }
                TriggerMode::Software => {
                    if !self.available("TriggerSoftware") {
                        return Err(unsupported_mode(
                            &self.name,
                            mode,
                            "it has no TriggerSoftware command",
                        ));
                    }
                    out.push(self.set_enum("TriggerSource", "Software", &setting)?);
                    out.push(self.set_enum("TriggerMode", "On", &setting)?);
                }
                TriggerMode::External { line } => {
                    out.push(self.set_enum("TriggerSource", line, &setting)?);
                    if self.available("TriggerActivation") {
                        if self
                            .entries("TriggerActivation")
                            .iter()
                            .any(|e| e == "RisingEdge")
                        {
                            out.push(self.set_enum("TriggerActivation", "RisingEdge", &setting)?);
                        } else {
                            let read = self
                                .camera
                                .string("TriggerActivation")
                                .ok()
                                .map(|s| s.to_string());
                            out.push(
                                DeviceSetting::new(
                                    "TriggerActivation",
                                    Some("RisingEdge".into()),
                                    read,
                                )
                                .with_note("the camera has no RisingEdge activation: left as is"),
                            );
                        }
                    } else {
                        out.push(
                            DeviceSetting::new(
                                "TriggerActivation",
                                Some("RisingEdge".into()),
                                None,
                            )
                            .with_note("the camera has no TriggerActivation feature"),
                        );
                    }
                    out.push(self.set_enum("TriggerMode", "On", &setting)?);
                }
            }
        }

        // Frame rate: asked for, or, when triggered, out of the way of the trigger.
        let has_rate_enable = self.available("AcquisitionFrameRateEnable");
        match self.config.frame_rate_hz {
            Some(hz) => {
                let t0 = Instant::now();
                if let Err(e) = self.camera.set_frame_rate(hz) {
                    if e.kind::<aravis::DeviceError>().is_some() {
                        return Err(self.control_error("AcquisitionFrameRate", &e, t0));
                    }
                    return Err(DeviceError::Config {
                        setting: "rig.camera.frame_rate_hz".into(),
                        reason: format!("{}: frame rate {hz} Hz refused: {}", self.name, msg(&e)),
                    });
                }
                let read = self.camera.frame_rate().ok();
                let mut s = DeviceSetting::new(
                    "AcquisitionFrameRate",
                    Some(fmt_f64(hz)),
                    read.map(fmt_f64),
                );
                if read.is_some_and(|r| !same(hz, r)) {
                    s = s.with_note("the camera rounded or clamped it");
                }
                out.push(s);
            }
            None if triggered && has_rate_enable => {
                let t0 = Instant::now();
                if let Err(e) = self.camera.set_boolean("AcquisitionFrameRateEnable", false) {
                    return Err(self.control_error("AcquisitionFrameRateEnable", &e, t0));
                }
                let read = self.camera.boolean("AcquisitionFrameRateEnable").ok();
                out.push(
                    DeviceSetting::new(
                        "AcquisitionFrameRateEnable",
                        Some("false".into()),
                        read.map(|b| b.to_string()),
                    )
                    .with_note("so the frame rate does not hold back triggers"),
                );
            }
            None => {
                if let Ok(r) = self.camera.frame_rate() {
                    out.push(
                        DeviceSetting::new("AcquisitionFrameRate", None, Some(fmt_f64(r)))
                            .with_note("left as the camera was set"),
                    );
                }
            }
        }

        if self.available("AcquisitionMode") {
            let t0 = Instant::now();
            if let Err(e) = self
                .camera
                .set_acquisition_mode(AcquisitionMode::Continuous)
            {
                return Err(self.control_error("AcquisitionMode = Continuous", &e, t0));
            }
            let read = self
                .camera
                .string("AcquisitionMode")
                .ok()
                .map(|s| s.to_string());
            out.push(DeviceSetting::new(
                "AcquisitionMode",
                Some("Continuous".into()),
                read,
            ));
        } else {
            out.push(
                DeviceSetting::new("AcquisitionMode", Some("Continuous".into()), None)
                    .with_note("the camera has no AcquisitionMode feature"),
            );
        }
        Ok(out)
    }

    /// Creates the stream, queues the buffers and starts acquisition.
    fn start_stream(&mut self, out: &mut Vec<DeviceSetting>) -> Result<(), DeviceError> {
        let loopback = self
            .listed
            .address
            .as_deref()
            .and_then(|a| a.parse::<Ipv4Addr>().ok())
            .is_some_and(|a| a.is_loopback());
        if self.is_gv {
            if loopback {
                // Aravis' packet socket (AF_PACKET, used when the process may open one, e.g.
                // as root) received nothing from a camera on the loopback interface.
                self.camera
                    .gv_set_stream_options(GvStreamOption::PACKET_SOCKET_DISABLED);
                out.push(
                    DeviceSetting::new("stream.packet_socket", None, Some("off".into()))
                        .with_note("loopback camera: Aravis' packet socket receives nothing on lo"),
                );
            } else {
                self.camera.gv_set_stream_options(GvStreamOption::NONE);
                out.push(
                    DeviceSetting::new("stream.packet_socket", None, Some("Aravis default".into()))
                        .with_note(
                            "used when the process has CAP_NET_RAW (root), else a UDP socket",
                        ),
                );
            }
        }
        let t0 = Instant::now();
        let stream = match self.camera.create_stream() {
            Ok(s) => s,
            Err(e) => return Err(self.control_error("creating the stream", &e, t0)),
        };
        let payload = self
            .camera
            .payload()
            .map_err(|e| self.failed(format!("PayloadSize: {}", msg(&e))))?;
        let payload_bytes = usize::try_from(payload).unwrap_or(0);
        if payload_bytes == 0 {
            return Err(self.failed("the camera reports a payload of 0 bytes"));
        }
        out.push(DeviceSetting::new(
            "PayloadSize",
            None,
            Some(payload.to_string()),
        ));

        let link_bytes_per_s = if self.is_gv {
            let mbps = if self.available("GevLinkSpeed") {
                self.camera
                    .integer("GevLinkSpeed")
                    .ok()
                    .filter(|v| *v > 0)
                    .map(|v| v as f64)
            } else {
                None
            };
            out.push(match mbps {
                Some(v) => DeviceSetting::new("GevLinkSpeed", None, Some(format!("{v} Mb/s"))),
                None => DeviceSetting::new("GevLinkSpeed", None, None).with_note(format!(
                    "the camera does not report it: {DEFAULT_GIGE_LINK_MBPS} Mb/s assumed"
                )),
            });
            mbps.unwrap_or(DEFAULT_GIGE_LINK_MBPS) * 1e6 / 8.0
        } else {
            let bps = if self.available("DeviceLinkSpeed") {
                self.camera
                    .integer("DeviceLinkSpeed")
                    .ok()
                    .filter(|v| *v > 0)
                    .map(|v| v as f64)
            } else {
                None
            };
            out.push(match bps {
                Some(v) => DeviceSetting::new("DeviceLinkSpeed", None, Some(format!("{v} B/s"))),
                None => DeviceSetting::new("DeviceLinkSpeed", None, None).with_note(format!(
                    "the camera does not report it: {DEFAULT_USB3_BYTES_PER_S} B/s assumed"
                )),
            });
            bps.unwrap_or(DEFAULT_USB3_BYTES_PER_S)
        };
        self.margin_ns = arrival_margin_ns(payload_bytes, link_bytes_per_s);
        out.push(DeviceSetting::new("timestamp", None, Some("host-receive".into())).with_note(format!(
            "exposure start = Aravis system timestamp (CLOCK_REALTIME at the leader packet) - exposure - {:.0} us (one frame's transfer at the link rate + {} us host latency)",
            self.margin_ns as f64 / 1e3,
            HOST_LATENCY_MARGIN_NS / 1000
        )));

        if let Some(gv) = stream.downcast_ref::<GvStream>() {
            let wanted = MIN_SOCKET_BUFFER_BYTES.max(payload_bytes.saturating_mul(2));
            let wanted_i32 = i32::try_from(wanted).unwrap_or(i32::MAX);
            gv.set_socket_buffer(GvStreamSocketBuffer::Fixed);
            gv.set_socket_buffer_size(wanted_i32);
            let mut s = DeviceSetting::new(
                "stream.socket_buffer_bytes",
                Some(wanted.to_string()),
                Some(gv.socket_buffer_size().to_string()),
            );
            if let Some(cap) = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
                .ok()
                .and_then(|t| t.trim().parse::<usize>().ok())
            {
                if cap < wanted {
                    warn!(camera = %self.name, wanted, rmem_max = cap, "the kernel caps the stream socket buffer: frames may lose packets (sysctl -w net.core.rmem_max=...)");
                    s = s.with_note(format!("the kernel caps it at net.core.rmem_max = {cap}: raise it (docs/aravis.md)"));
                }
            }
            out.push(s);
            out.push(
                DeviceSetting::new(
                    "stream.packet_resend",
                    None,
                    Some(format!("{:?}", gv.packet_resend())),
                )
                .with_note("Never where the camera does not offer resends"),
            );
            out.push(
                DeviceSetting::new(
                    "stream.frame_retention_us",
                    None,
                    Some(gv.frame_retention().to_string()),
                )
                .with_note("an incomplete frame is given up this long after its last packet"),
            );
            match self.camera.gv_get_packet_size() {
                Ok(p) => {
                    let mut s = DeviceSetting::new(
                        "GevSCPSPacketSize",
                        self.config.packet_size.map(|p| p.to_string()),
                        Some(p.to_string()),
                    );
                    if self.config.packet_size.is_some_and(|want| want != p) {
                        s = s.with_note("the camera or Aravis' packet-size negotiation changed it");
                    }
                    out.push(s);
                }
                Err(e) => out.push(
                    DeviceSetting::new(
                        "GevSCPSPacketSize",
                        self.config.packet_size.map(|p| p.to_string()),
                        None,
                    )
                    .with_note(format!("cannot read it back: {}", msg(&e))),
                ),
            }
        }

        let buffers = self.config.buffers.max(1);
        for _ in 0..buffers {
            stream.push_buffer(Buffer::new_allocate(payload_bytes));
        }
        out.push(DeviceSetting::new(
            "stream.buffers",
            Some(self.config.buffers.to_string()),
            Some(buffers.to_string()),
        ));
        self.stream = Some(stream);
        let t0 = Instant::now();
        if let Err(e) = self.camera.start_acquisition() {
            let err = self.control_error("AcquisitionStart", &e, t0);
            self.stop_stream();
            return Err(err);
        }
        Ok(())
    }

    fn check_connected(&mut self) -> Result<(), DeviceError> {
        if self.control_lost.load(Ordering::SeqCst) {
            self.unreachable = true;
            return Err(DeviceError::Disconnected {
                device: self.name.clone(),
                reason: "the camera stopped answering its control channel (Aravis: control lost)"
                    .into(),
            });
        }
        Ok(())
    }

    fn not_started(&self) -> DeviceError {
        self.failed("not acquiring: set_trigger_mode must be called first")
    }

    /// The frame in `buffer`, or why it is not one.
    fn frame_from_buffer(&mut self, buffer: &Buffer) -> Result<Frame, Rejected> {
        let raw_id = buffer.frame_id();
        let status = buffer.status();
        if status != BufferStatus::Success {
            let why = match status {
                BufferStatus::Timeout => "not all packets arrived within the frame retention",
                BufferStatus::MissingPackets => "packets missing",
                BufferStatus::SizeMismatch => "the image did not fit the buffer",
                BufferStatus::WrongPacketId => "a packet with a wrong id",
                BufferStatus::Aborted => "acquisition stopped while it filled",
                _ => "not completed",
            };
            return Err(Rejected::Discard {
                reason: format!("{status:?}"),
                detail: format!("frame id {raw_id}: {status:?} ({why})"),
            });
        }
        let payload = buffer.payload_type();
        if !matches!(
            payload,
            BufferPayloadType::Image | BufferPayloadType::ExtendedChunkData
        ) || buffer.n_parts() == 0
        {
            return Err(Rejected::Discard {
                reason: "NotAnImage".into(),
                detail: format!("frame id {raw_id}: payload {payload:?}, not an image"),
            });
        }
        if self.is_gv && raw_id == 0 {
            return Err(Rejected::Discard {
                reason: "FrameIdZero".into(),
                detail: "frame id 0 (invalid on GigE Vision: the leader never arrived)".into(),
            });
        }
        let format = buffer.image_pixel_format();
        let Some(decoding) = pixel_decoding(format) else {
            return Err(Rejected::Fail(self.failed(format!(
                "frame id {raw_id} is in pixel format 0x{:08x}, which skinrig does not decode ({DECODED_FORMATS})",
                format.raw()
            ))));
        };
        let width = usize::try_from(buffer.image_width()).unwrap_or(0);
        let height = usize::try_from(buffer.image_height()).unwrap_or(0);
        let (x_padding, _) = buffer.image_padding();
        let data = buffer.image_data();
        let image = match decode_image(
            &decoding,
            width,
            height,
            usize::try_from(x_padding).unwrap_or(0),
            &data,
        ) {
            Ok(image) => image,
            Err(why) => {
                return Err(Rejected::Discard {
                    reason: "ShortImage".into(),
                    detail: format!("frame id {raw_id}: {why}"),
                })
            }
        };
        let system_ns = buffer.system_timestamp();
        let now_ns = self.clock.now_ns();
        let arrival_ns = if system_ns == 0 {
            now_ns
        } else if self.clock_is_host {
            // A stamp before the rig clock's origin maps to nothing: that frame is older
            // than the rig, the earliest instant the clock has.
            self.clock
                .from_host_ns(HostTime::Realtime(system_ns))
                .unwrap_or(0)
                .min(now_ns)
        } else {
            now_ns
        };
        let sequence = self.ids.unwrap_id(raw_id);
        debug!(camera = %self.name, raw_id, sequence, camera_timestamp_ns = buffer.timestamp(),
               system_timestamp_ns = system_ns, "frame");
        self.delivered += 1;
        Ok(Frame {
            sequence,
            exposure_start_ns: exposure_start_estimate_ns(
                arrival_ns,
                self.exposure_us,
                self.margin_ns,
            ),
            exposure_us: self.exposure_us,
            timestamp: TimestampKind::HostReceive,
            image,
        })
    }
}

fn found_list(devices: &[GenicamDevice]) -> String {
    if devices.is_empty() {
        "Aravis finds no GenICam camera (GigE Vision: same subnet, rp_filter, firewall on UDP \
         3956; USB3 Vision: udev permissions; see docs/aravis.md)"
            .into()
    } else {
        let names: Vec<String> = devices.iter().map(GenicamDevice::describe).collect();
        format!("Aravis finds: {}", names.join("; "))
    }
}

impl Camera for AravisCamera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    /// Aravis' counters by their names (`n_completed_buffers`, `n_missing_packets`, ...), summed
    /// over every stream this camera created, and skinrig's: `delivered_frames`, and
    /// `discarded_<reason>` per reason a buffer was not returned (`discarded_Timeout`, ...).
    /// The stamp is the host's arrival less the exposure and the transfer margin.
    fn timestamp_uncertainty_ns(&self) -> u64 {
        let exposure_ns = if self.exposure_us.is_finite() && self.exposure_us > 0.0 {
            (self.exposure_us * 1e3).round() as u64
        } else {
            0
        };
        self.margin_ns.saturating_add(exposure_ns)
    }

    fn stream_stats(&self) -> BTreeMap<String, u64> {
        let s = self.statistics();
        let mut out = s.aravis;
        out.insert("delivered_frames".into(), s.delivered_frames);
        for (reason, n) in s.discarded_buffers {
            out.insert(format!("discarded_{reason}"), n);
        }
        out
    }

    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError> {
        self.check_connected()?;
        let mut out = Vec::new();

        // Exposure: manual, timed (not the trigger pulse's width), within the camera's range.
        if self.available("ExposureAuto") {
            out.push(self.set_enum("ExposureAuto", "Off", "camera.exposure_us")?);
        } else {
            out.push(
                DeviceSetting::new("ExposureAuto", Some("Off".into()), None)
                    .with_note("the camera has no ExposureAuto feature"),
            );
        }
        if self.available("ExposureMode") {
            out.push(self.set_enum("ExposureMode", "Timed", "camera.exposure_us")?);
        }
        let exposure_feature = if self.available("ExposureTime") {
            "ExposureTime"
        } else if self.available("ExposureTimeAbs") {
            "ExposureTimeAbs"
        } else {
            return Err(DeviceError::Config {
                setting: "camera.exposure_us".into(),
                reason: format!(
                    "{}: the camera has no ExposureTime or ExposureTimeAbs feature",
                    self.name
                ),
            });
        };
        let want = settings.exposure_us;
        if !want.is_finite() || want <= 0.0 {
            return Err(DeviceError::Config {
                setting: "camera.exposure_us".into(),
                reason: format!("must be > 0 µs, got {want}"),
            });
        }
        // Checked here: the camera's own range check is not to be relied on (Aravis' fake
        // camera takes values far beyond the bounds it reports).
        if let Ok((lo, hi)) = self.camera.exposure_time_bounds() {
            if want < lo || want > hi {
                return Err(DeviceError::Config {
                    setting: "camera.exposure_us".into(),
                    reason: format!("{}: {want} µs is outside the camera's {exposure_feature} range {lo}..={hi} µs", self.name),
                });
            }
        }
        let t0 = Instant::now();
        if let Err(e) = self.camera.set_exposure_time(want) {
            return Err(self.control_error(exposure_feature, &e, t0));
        }
        let got = self.camera.exposure_time().map_err(|e| {
            self.failed(format!(
                "{exposure_feature}: cannot read it back: {}",
                msg(&e)
            ))
        })?;
        let mut s = DeviceSetting::new(exposure_feature, Some(fmt_f64(want)), Some(fmt_f64(got)));
        if !same(want, got) {
            s = s.with_note("µs; the camera rounded or clamped it");
        }
        out.push(s);
        self.exposure_us = got;

        // Gain.
        if self.available("GainAuto") {
            out.push(self.set_enum("GainAuto", "Off", "camera.gain_db")?);
        } else {
            out.push(
                DeviceSetting::new("GainAuto", Some("Off".into()), None)
                    .with_note("the camera has no GainAuto feature"),
            );
        }
        let gain_feature = ["Gain", "GainAbs", "GainRaw"]
            .into_iter()
            .find(|f| self.available(f));
        let want_gain = settings.gain_db;
        match gain_feature {
            None => {
                if want_gain != 0.0 {
                    return Err(DeviceError::Config {
                        setting: "camera.gain_db".into(),
                        reason: format!("{}: the camera has no Gain, GainAbs or GainRaw feature; only 0 dB can be asked", self.name),
                    });
                }
                out.push(
                    DeviceSetting::new("Gain", Some(fmt_f64(want_gain)), None)
                        .with_note("the camera has no gain control"),
                );
                self.gain_db = 0.0;
            }
            Some(feature) => {
                if !want_gain.is_finite() {
                    return Err(DeviceError::Config {
                        setting: "camera.gain_db".into(),
                        reason: format!("must be finite, got {want_gain}"),
                    });
                }
                if let Ok((lo, hi)) = self.camera.gain_bounds() {
                    if want_gain < lo || want_gain > hi {
                        return Err(DeviceError::Config {
                            setting: "camera.gain_db".into(),
                            reason: format!("{}: {want_gain} is outside the camera's {feature} range {lo}..={hi}", self.name),
                        });
                    }
                }
                let t0 = Instant::now();
                if let Err(e) = self.camera.set_gain(want_gain) {
                    return Err(self.control_error(feature, &e, t0));
                }
                let got = self.camera.gain().map_err(|e| {
                    self.failed(format!("{feature}: cannot read it back: {}", msg(&e)))
                })?;
                let mut s =
                    DeviceSetting::new(feature, Some(fmt_f64(want_gain)), Some(fmt_f64(got)));
                let mut notes = Vec::new();
                if feature == "GainRaw" {
                    notes.push("GainRaw is in the camera's own units, not dB (the camera has no Gain feature): gain_db was written as a raw value".to_string());
                }
                if !same(want_gain, got) {
                    notes.push("the camera rounded or clamped it".to_string());
                }
                if !notes.is_empty() {
                    s = s.with_note(notes.join("; "));
                }
                out.push(s);
                self.gain_db = got;
            }
        }
        self.control_settings = out;

        let mut accepted = AcceptedCameraSettings::new(self.exposure_us, self.gain_db);
        accepted.settings = self.report();
        Ok(accepted)
    }

    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError> {
        self.check_connected()?;
        self.stop_stream();
        self.mode = None;
        let mut out = self.apply_trigger(mode)?;
        self.start_stream(&mut out)?;
        info!(camera = %self.name, %mode, "acquisition started");
        self.trigger_settings = out;
        self.mode = Some(mode.clone());
        Ok(())
    }

    fn software_trigger(&mut self) -> Result<(), DeviceError> {
        self.check_connected()?;
        match &self.mode {
            Some(TriggerMode::Software) => {}
            Some(other) => {
                return Err(DeviceError::Config {
                    setting: "rig.trigger".into(),
                    reason: format!(
                        "{}: software trigger asked while the camera is in {other} mode",
                        self.name
                    ),
                })
            }
            None => return Err(self.not_started()),
        }
        let t0 = Instant::now();
        if let Err(e) = self.camera.software_trigger() {
            return Err(self.control_error("TriggerSoftware", &e, t0));
        }
        Ok(())
    }

    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
        let started = Instant::now();
        let timeout = Duration::from_nanos(timeout_ns);
        let stream = self.stream.clone().ok_or_else(|| self.not_started())?;
        let mut discarded_here: Vec<String> = Vec::new();
        let mut polled = false;
        loop {
            self.check_connected()?;
            let elapsed = started.elapsed();
            // A zero timeout still looks once at what is queued.
            if elapsed >= timeout && polled {
                let mode = self
                    .mode
                    .as_ref()
                    .map_or_else(|| "?".to_string(), |m| m.to_string());
                let mut what = format!("a complete frame ({mode} mode)");
                if !discarded_here.is_empty() {
                    let shown: Vec<&str> =
                        discarded_here.iter().take(4).map(String::as_str).collect();
                    what.push_str(&format!(
                        "; {} incomplete buffer(s) discarded meanwhile: {}{}",
                        discarded_here.len(),
                        shown.join("; "),
                        if discarded_here.len() > shown.len() {
                            "; ..."
                        } else {
                            ""
                        }
                    ));
                }
                return Err(DeviceError::Timeout {
                    device: self.name.clone(),
                    what,
                    waited_ms: elapsed.as_secs_f64() * 1e3,
                });
            }
            polled = true;
            let slice = timeout.saturating_sub(elapsed).min(POLL_SLICE);
            let slice_us = u64::try_from(slice.as_micros()).unwrap_or(u64::MAX).max(1);
            let Some(buffer) = stream.timeout_pop_buffer(slice_us) else {
                continue;
            };
            let outcome = self.frame_from_buffer(&buffer);
            // The buffer goes back to the stream whatever it held: the image is copied out.
            stream.push_buffer(buffer);
            match outcome {
                Ok(frame) => return Ok(frame),
                Err(Rejected::Fail(e)) => return Err(e),
                Err(Rejected::Discard { reason, detail }) => {
                    debug!(camera = %self.name, %detail, "discarding a buffer");
                    *self.discarded.entry(reason).or_insert(0) += 1;
                    discarded_here.push(detail);
                }
            }
        }
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        let dead = self.unreachable || self.control_lost.load(Ordering::SeqCst);
        // A dead camera's stream is released with the camera, below; a live one is stopped
        // here (AcquisitionStop, then the receive thread).
        let stream = if dead {
            let stream = self.stream.take();
            if let Some(s) = &stream {
                add_counters(&mut self.past_counters, &stream_counters(s));
            }
            stream
        } else {
            self.stop_stream();
            None
        };
        let stats = self.statistics();
        info!(camera = %self.name, %stats, "closing Aravis camera");
        let device = self.device.take();
        if let (Some(device), Some(id)) = (device.as_ref(), self.control_lost_handler.take()) {
            device.disconnect(id);
        }
        // SAFETY: `self.camera` is not used after this: `drop` is the last use of `self`.
        let camera = unsafe { ManuallyDrop::take(&mut self.camera) };
        if dead {
            // Releasing a GigE Vision camera that went away waits on GVCP timeouts inside
            // Aravis (the stream's and the control channel's release, about 2.5 s each, and
            // the heartbeat); nothing is left to save, so the caller does not wait for it.
            let name = self.name.clone();
            let spawned = std::thread::Builder::new()
                .name("aravis-release".into())
                .spawn(move || {
                    drop(stream);
                    drop(device);
                    drop(camera);
                    debug!(camera = %name, "released the unreachable camera");
                });
            if let Err(e) = spawned {
                // The closure, and with it the camera, was dropped on this thread.
                warn!(camera = %self.name, error = %e, "cannot release the camera on a thread: released it here");
            }
        } else {
            drop(device);
            drop(camera);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gvsp_frame_ids_unwrap_across_65535() {
        let mut u = FrameIdUnwrapper::new(false);
        assert_eq!(u.unwrap_id(65_533), 65_533);
        assert_eq!(u.unwrap_id(65_535), 65_535); // 65534 lost
        assert_eq!(u.unwrap_id(1), 65_536); // 0 is skipped on the wire
        assert_eq!(u.unwrap_id(3), 65_538);
        // A late, re-delivered buffer lands behind the newest, not a lap ahead.
        assert_eq!(u.unwrap_id(65_535), 65_535);
        assert_eq!(u.unwrap_id(4), 65_539);
    }

    #[test]
    fn a_restarted_stream_continues_the_count() {
        let mut u = FrameIdUnwrapper::new(false);
        assert_eq!(u.unwrap_id(500), 500);
        u.resync();
        assert_eq!(u.unwrap_id(1), 501);
        assert_eq!(u.unwrap_id(2), 502);
    }

    #[test]
    fn wide_ids_are_taken_as_they_come() {
        let mut u = FrameIdUnwrapper::new(true);
        assert_eq!(u.unwrap_id(0), 0);
        assert_eq!(u.unwrap_id(70_000), 70_000);
        let mut g = FrameIdUnwrapper::new(false);
        g.unwrap_id(10);
        assert_eq!(g.unwrap_id(100_000), 100_000); // switches to 64-bit ids
    }

    #[test]
    fn decodes_mono16_little_endian_with_line_padding() {
        let d = pixel_decoding(PixelFormat::MONO_16).expect("Mono16");
        // 2x2 pixels, 1 byte of padding after the first line.
        let data = [0x34, 0x12, 0xff, 0x0f, 0xee, 0x01, 0x00, 0x02, 0x00];
        let img = decode_image(&d, 2, 2, 1, &data).expect("decodes");
        assert_eq!(img.data(), &[4660.0, 4095.0, 1.0, 2.0]);
        assert!(decode_image(&d, 2, 2, 1, &data[..8]).is_err());
    }

    #[test]
    fn decodes_rgb_and_bgr_and_keeps_bayer_raw() {
        let rgb = pixel_decoding(PixelFormat::RGB_8_PACKED).expect("RGB8");
        let bgr = pixel_decoding(PixelFormat::BGR_8_PACKED).expect("BGR8");
        let px = [10u8, 20, 30];
        assert_eq!(
            decode_image(&rgb, 1, 1, 0, &px).expect("rgb").data(),
            &[10.0, 20.0, 30.0]
        );
        assert_eq!(
            decode_image(&bgr, 1, 1, 0, &px).expect("bgr").data(),
            &[30.0, 20.0, 10.0]
        );
        let bayer = pixel_decoding(PixelFormat::BAYER_RG_12).expect("BayerRG12");
        assert_eq!(
            (bayer.channels, bayer.bit_depth, bayer.bayer),
            (1, 12, Some("RGGB"))
        );
    }

    #[test]
    fn packed_and_yuv_formats_are_not_decoded() {
        assert!(pixel_decoding(PixelFormat::MONO_12_PACKED).is_none());
        assert!(pixel_decoding(PixelFormat::YUV_422_PACKED).is_none());
    }

    #[test]
    fn the_exposure_estimate_errs_early() {
        // 512x512 Mono8 at 1 Gb/s: 2.1 ms transfer + 1 ms host latency.
        let m = arrival_margin_ns(262_144, 125e6);
        assert_eq!(m, 2_097_152 + HOST_LATENCY_MARGIN_NS);
        assert_eq!(
            exposure_start_estimate_ns(100_000_000, 1000.0, m),
            100_000_000 - 1_000_000 - m
        );
        assert_eq!(exposure_start_estimate_ns(10, 1000.0, m), 0);
    }
}
