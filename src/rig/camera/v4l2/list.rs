//! `skinrig cameras`: every `/dev/video*` node with what its driver reports — identity,
//! capabilities, formats with their sizes and frame intervals, and controls with their ranges
//! and current values.

use std::fs::OpenOptions;
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;

use serde::Serialize;

use super::controls::{self, ControlInfo};
use super::node_caps;
use super::sys::{self, raw};
use crate::rig::camera::pixels::{self, Kind, YuvMatrix};
use crate::rig::DeviceError;

/// One V4L2 node.
#[derive(Debug, Clone, Default, Serialize)]
pub struct V4l2Device {
    /// `/dev/video0`.
    pub path: String,
    /// Why the node could not be opened or queried; the other fields are then empty.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub driver: String,
    pub card: String,
    pub bus: String,
    /// `6.1.195`.
    pub driver_version: String,
    /// This node's capabilities (`video-capture`, `streaming`, ...).
    pub capabilities: Vec<&'static str>,
    /// A single-planar streaming capture node: what `rig.camera = "v4l2"` can open.
    pub usable: bool,
    pub formats: Vec<V4l2Format>,
    pub controls: Vec<ControlInfo>,
}

#[derive(Debug, Clone, Serialize)]
pub struct V4l2Format {
    /// `YUYV`, `GREY`, `Y16`, `MJPG`.
    pub fourcc: String,
    pub description: String,
    /// Whether skinrig's V4L2 backend takes it (raw greyscale, Bayer, packed YUV 4:2:2, RGB24).
    pub supported: bool,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub compressed: bool,
    /// Converted by libv4l or the driver, not native to the sensor.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub emulated: bool,
    pub sizes: Vec<FrameSize>,
}

#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum FrameSize {
    Discrete {
        width: u32,
        height: u32,
        intervals: Vec<FrameInterval>,
    },
    /// A range of sizes (`continuous` has step 1).
    Stepwise {
        min_width: u32,
        max_width: u32,
        step_width: u32,
        min_height: u32,
        max_height: u32,
        step_height: u32,
    },
}

#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum FrameInterval {
    /// `numerator/denominator` seconds per frame.
    Discrete {
        numerator: u32,
        denominator: u32,
        fps: f64,
    },
    Stepwise {
        min_s: f64,
        max_s: f64,
        step_s: f64,
    },
}

fn capability_names(caps: u32) -> Vec<&'static str> {
    const NAMES: [(u32, &str); 14] = [
        (raw::V4L2_CAP_VIDEO_CAPTURE, "video-capture"),
        (raw::V4L2_CAP_VIDEO_CAPTURE_MPLANE, "video-capture-mplane"),
        (raw::V4L2_CAP_VIDEO_OUTPUT, "video-output"),
        (raw::V4L2_CAP_VIDEO_OUTPUT_MPLANE, "video-output-mplane"),
        (raw::V4L2_CAP_VIDEO_M2M, "video-m2m"),
        (raw::V4L2_CAP_VIDEO_M2M_MPLANE, "video-m2m-mplane"),
        (raw::V4L2_CAP_VIDEO_OVERLAY, "video-overlay"),
        (raw::V4L2_CAP_META_CAPTURE, "meta-capture"),
        (raw::V4L2_CAP_TUNER, "tuner"),
        (raw::V4L2_CAP_AUDIO, "audio"),
        (raw::V4L2_CAP_READWRITE, "read-write"),
        (raw::V4L2_CAP_STREAMING, "streaming"),
        (raw::V4L2_CAP_EXT_PIX_FORMAT, "extended-pix-format"),
        (raw::V4L2_CAP_TOUCH, "touch"),
    ];
    NAMES
        .iter()
        .filter(|(bit, _)| caps & bit != 0)
        .map(|&(_, n)| n)
        .collect()
}

/// Every `/dev/video*` node, in numeric order. A node that cannot be opened or queried is
/// listed with its `error` (permission denied, busy, not V4L2), not left out. Fails only when
/// `/dev` cannot be read.
pub fn list() -> Result<Vec<V4l2Device>, DeviceError> {
    let dir = std::fs::read_dir("/dev")
        .map_err(|e| DeviceError::failed("V4L2", format!("cannot read /dev: {e}")))?;
    let mut nodes: Vec<(u32, String)> = dir
        .filter_map(|entry| entry.ok())
        .filter_map(|entry| {
            let name = entry.file_name().to_string_lossy().into_owned();
            let n = name.strip_prefix("video")?.parse::<u32>().ok()?;
            Some((n, format!("/dev/{name}")))
        })
        .collect();
    nodes.sort();
    Ok(nodes.into_iter().map(|(_, path)| describe(&path)).collect())
}

/// One node (also used by tests on a path of their choice).
pub fn describe(path: &str) -> V4l2Device {
    let mut dev = V4l2Device {
        path: path.to_string(),
        ..V4l2Device::default()
    };
    let file = match OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
    {
        Ok(f) => f,
        Err(e) => {
            let hint = if e.kind() == std::io::ErrorKind::PermissionDenied {
                " (add the user to the `video` group)"
            } else {
                ""
            };
            dev.error = Some(format!("cannot open: {e}{hint}"));
            return dev;
        }
    };
    let fd = file.as_raw_fd();
    let mut cap: raw::v4l2_capability = sys::zeroed();
    if let Err(e) = sys::querycap(fd, &mut cap) {
        dev.error = Some(format!("VIDIOC_QUERYCAP failed: {e} (not a V4L2 device)"));
        return dev;
    }
    dev.driver = sys::c_text(&cap.driver);
    dev.card = sys::c_text(&cap.card);
    dev.bus = sys::c_text(&cap.bus_info);
    dev.driver_version = format!(
        "{}.{}.{}",
        (cap.version >> 16) & 0xff,
        (cap.version >> 8) & 0xff,
        cap.version & 0xff
    );
    let caps = node_caps(&cap);
    dev.capabilities = capability_names(caps);
    dev.usable = caps & raw::V4L2_CAP_VIDEO_CAPTURE != 0 && caps & raw::V4L2_CAP_STREAMING != 0;
    if caps & raw::V4L2_CAP_VIDEO_CAPTURE != 0 {
        dev.formats = formats(fd);
    }
    match controls::enumerate(fd) {
        Ok(c) => dev.controls = c,
        Err(e) => dev.error = Some(format!("listing controls failed: {e}")),
    }
    dev
}

fn formats(fd: RawFd) -> Vec<V4l2Format> {
    sys::capture_formats(fd)
        .into_iter()
        .map(|d| {
            let kind = pixels::kind_of(d.pixelformat, YuvMatrix::BT601);
            V4l2Format {
                fourcc: sys::fourcc_text(d.pixelformat),
                description: sys::c_text(&d.description),
                supported: matches!(kind, Kind::Raw(_)),
                compressed: d.flags & raw::V4L2_FMT_FLAG_COMPRESSED != 0
                    || kind == Kind::Compressed,
                emulated: d.flags & raw::V4L2_FMT_FLAG_EMULATED != 0,
                sizes: sizes(fd, d.pixelformat),
            }
        })
        .collect()
}

fn sizes(fd: RawFd, fourcc: u32) -> Vec<FrameSize> {
    let mut out = Vec::new();
    for index in 0..256 {
        let mut s: raw::v4l2_frmsizeenum = sys::zeroed();
        s.index = index;
        s.pixel_format = fourcc;
        if sys::enum_framesizes(fd, &mut s).is_err() {
            break;
        }
        if s.type_ == raw::v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_DISCRETE {
            // SAFETY: DISCRETE fills `discrete`.
            let d = unsafe { s.__bindgen_anon_1.discrete };
            out.push(FrameSize::Discrete {
                width: d.width,
                height: d.height,
                intervals: intervals(fd, fourcc, d.width, d.height),
            });
        } else {
            // SAFETY: STEPWISE and CONTINUOUS fill `stepwise`.
            let w = unsafe { s.__bindgen_anon_1.stepwise };
            out.push(FrameSize::Stepwise {
                min_width: w.min_width,
                max_width: w.max_width,
                step_width: w.step_width,
                min_height: w.min_height,
                max_height: w.max_height,
                step_height: w.step_height,
            });
            // A stepwise range is one entry.
            break;
        }
    }
    out
}

fn fraction_s(f: raw::v4l2_fract) -> f64 {
    if f.denominator == 0 {
        0.0
    } else {
        f64::from(f.numerator) / f64::from(f.denominator)
    }
}

fn intervals(fd: RawFd, fourcc: u32, width: u32, height: u32) -> Vec<FrameInterval> {
    let mut out = Vec::new();
    for index in 0..256 {
        let mut i: raw::v4l2_frmivalenum = sys::zeroed();
        i.index = index;
        i.pixel_format = fourcc;
        i.width = width;
        i.height = height;
        if sys::enum_frameintervals(fd, &mut i).is_err() {
            break;
        }
        if i.type_ == raw::v4l2_frmivaltypes_V4L2_FRMIVAL_TYPE_DISCRETE {
            // SAFETY: DISCRETE fills `discrete`.
            let d = unsafe { i.__bindgen_anon_1.discrete };
            let s = fraction_s(d);
            out.push(FrameInterval::Discrete {
                numerator: d.numerator,
                denominator: d.denominator,
                fps: if s > 0.0 { 1.0 / s } else { 0.0 },
            });
        } else {
            // SAFETY: STEPWISE and CONTINUOUS fill `stepwise`.
            let w = unsafe { i.__bindgen_anon_1.stepwise };
            out.push(FrameInterval::Stepwise {
                min_s: fraction_s(w.min),
                max_s: fraction_s(w.max),
                step_s: fraction_s(w.step),
            });
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_v4l2_node_is_listed_with_its_error() {
        let d = describe("/dev/null");
        assert!(
            d.error.as_deref().is_some_and(|e| e.contains("QUERYCAP")),
            "{d:?}"
        );
        let d = describe("/dev/video-skinrig-none");
        assert!(
            d.error
                .as_deref()
                .is_some_and(|e| e.contains("cannot open")),
            "{d:?}"
        );
    }

    #[test]
    fn listing_never_fails_on_a_machine_without_cameras() {
        // This machine may or may not have /dev/video*; either way the call succeeds.
        assert!(list().is_ok());
    }
}
