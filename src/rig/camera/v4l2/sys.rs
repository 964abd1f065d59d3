//! The V4L2 ioctls this backend issues, each as a typed function.
//!
//! The structs are the `v4l` crate's bindgen output of `linux/videodev2.h` and the request codes
//! its `vidioc` table; the calls go through `v4l::v4l2::ioctl`. Nothing here uses the crate's
//! higher layers: in 0.14.0 `set_controls` sends the wrong size for integer controls,
//! `query_controls` panics on control types it does not know, and `MmapStream` queues every
//! buffer on its first `next()`, waits forever without `set_timeout` and panics in `Drop` when
//! STREAMOFF fails with anything but ENODEV. Pairing each request with its struct in one typed
//! function is what keeps the `unsafe` ioctl sound: the request code encodes the struct's size.

use std::io;
use std::os::fd::RawFd;
use std::os::raw::{c_int, c_void};

use v4l::v4l2::vidioc;
pub use v4l::v4l_sys as raw;

use raw::{
    v4l2_buffer, v4l2_capability, v4l2_control, v4l2_ext_control, v4l2_ext_controls, v4l2_fmtdesc,
    v4l2_format, v4l2_frmivalenum, v4l2_frmsizeenum, v4l2_query_ext_ctrl, v4l2_queryctrl,
    v4l2_querymenu, v4l2_requestbuffers, v4l2_streamparm,
};

pub const BUF_TYPE_VIDEO_CAPTURE: u32 = raw::v4l2_buf_type_V4L2_BUF_TYPE_VIDEO_CAPTURE;
pub const MEMORY_MMAP: u32 = raw::v4l2_memory_V4L2_MEMORY_MMAP;

/// C structs for which all-zero bytes are a valid value (integers, arrays, unions of those and
/// raw pointers, which zero makes null).
///
/// # Safety
/// Only for `repr(C)` plain-data types with no references, no `NonNull`, no enums with invalid
/// zero discriminants.
pub unsafe trait Plain: Copy {}

macro_rules! plain {
    ($($t:ty),* $(,)?) => { $( unsafe impl Plain for $t {} )* };
}
plain!(
    v4l2_buffer,
    v4l2_capability,
    v4l2_control,
    v4l2_ext_control,
    v4l2_ext_controls,
    v4l2_fmtdesc,
    v4l2_format,
    v4l2_frmivalenum,
    v4l2_frmsizeenum,
    v4l2_query_ext_ctrl,
    v4l2_queryctrl,
    v4l2_querymenu,
    v4l2_requestbuffers,
    v4l2_streamparm,
    c_int,
);

/// An all-zero V4L2 struct: what the API expects before the caller fills the fields it sets.
pub fn zeroed<T: Plain>() -> T {
    // SAFETY: `Plain` types are valid when all-zero.
    unsafe { std::mem::zeroed() }
}

/// One ioctl, retried on EINTR (a signal during a blocking call is not a device failure).
///
/// # Safety
/// `request` must be the V4L2 request whose argument type is `T` (its code encodes the size the
/// kernel reads and writes).
unsafe fn ioctl<T: Plain>(fd: RawFd, request: vidioc::_IOC_TYPE, arg: &mut T) -> io::Result<()> {
    loop {
        // SAFETY: `arg` is a live, exclusive `T`, and the caller vouches that `request` takes a `T`.
        match unsafe { v4l::v4l2::ioctl(fd, request, (arg as *mut T).cast::<c_void>()) } {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            other => return other,
        }
    }
}

macro_rules! typed_ioctl {
    ($(#[$doc:meta])* $name:ident, $request:ident, $t:ty) => {
        $(#[$doc])*
        pub fn $name(fd: RawFd, arg: &mut $t) -> io::Result<()> {
            // SAFETY: the request and its argument type are paired as in videodev2.h.
            unsafe { ioctl(fd, vidioc::$request, arg) }
        }
    };
}

typed_ioctl!(querycap, VIDIOC_QUERYCAP, v4l2_capability);
typed_ioctl!(enum_fmt, VIDIOC_ENUM_FMT, v4l2_fmtdesc);
typed_ioctl!(g_fmt, VIDIOC_G_FMT, v4l2_format);
typed_ioctl!(s_fmt, VIDIOC_S_FMT, v4l2_format);
typed_ioctl!(g_parm, VIDIOC_G_PARM, v4l2_streamparm);
typed_ioctl!(s_parm, VIDIOC_S_PARM, v4l2_streamparm);
typed_ioctl!(enum_framesizes, VIDIOC_ENUM_FRAMESIZES, v4l2_frmsizeenum);
typed_ioctl!(
    enum_frameintervals,
    VIDIOC_ENUM_FRAMEINTERVALS,
    v4l2_frmivalenum
);
typed_ioctl!(queryctrl, VIDIOC_QUERYCTRL, v4l2_queryctrl);
typed_ioctl!(query_ext_ctrl, VIDIOC_QUERY_EXT_CTRL, v4l2_query_ext_ctrl);
typed_ioctl!(querymenu, VIDIOC_QUERYMENU, v4l2_querymenu);
typed_ioctl!(g_ctrl, VIDIOC_G_CTRL, v4l2_control);
typed_ioctl!(s_ctrl, VIDIOC_S_CTRL, v4l2_control);
typed_ioctl!(reqbufs, VIDIOC_REQBUFS, v4l2_requestbuffers);
typed_ioctl!(querybuf, VIDIOC_QUERYBUF, v4l2_buffer);
typed_ioctl!(qbuf, VIDIOC_QBUF, v4l2_buffer);
typed_ioctl!(dqbuf, VIDIOC_DQBUF, v4l2_buffer);

/// Every format the node offers for video capture (VIDIOC_ENUM_FMT until it refuses, at most
/// 1024: a driver that never refuses cannot make this loop forever).
pub fn capture_formats(fd: RawFd) -> Vec<v4l2_fmtdesc> {
    let mut out = Vec::new();
    for index in 0..1024 {
        let mut d: v4l2_fmtdesc = zeroed();
        d.index = index;
        d.type_ = BUF_TYPE_VIDEO_CAPTURE;
        if enum_fmt(fd, &mut d).is_err() {
            break;
        }
        out.push(d);
    }
    out
}

pub fn streamon(fd: RawFd) -> io::Result<()> {
    let mut kind: c_int = BUF_TYPE_VIDEO_CAPTURE as c_int;
    // SAFETY: STREAMON takes a pointer to an int buffer type.
    unsafe { ioctl(fd, vidioc::VIDIOC_STREAMON, &mut kind) }
}

pub fn streamoff(fd: RawFd) -> io::Result<()> {
    let mut kind: c_int = BUF_TYPE_VIDEO_CAPTURE as c_int;
    // SAFETY: STREAMOFF takes a pointer to an int buffer type.
    unsafe { ioctl(fd, vidioc::VIDIOC_STREAMOFF, &mut kind) }
}

/// Reads or writes one 64-bit control through the extended API (the only way to reach
/// `INTEGER64` controls; `value64` is the union member the kernel uses for them).
fn ext_ctrl_64(fd: RawFd, id: u32, set: Option<i64>) -> io::Result<i64> {
    let mut ctrl: v4l2_ext_control = zeroed();
    ctrl.id = id;
    ctrl.__bindgen_anon_1.value64 = set.unwrap_or(0);
    let mut ctrls: v4l2_ext_controls = zeroed();
    ctrls.__bindgen_anon_1.which = raw::V4L2_CTRL_WHICH_CUR_VAL;
    ctrls.count = 1;
    ctrls.controls = &mut ctrl;
    let request = if set.is_some() {
        vidioc::VIDIOC_S_EXT_CTRLS
    } else {
        vidioc::VIDIOC_G_EXT_CTRLS
    };
    // SAFETY: G/S_EXT_CTRLS take a v4l2_ext_controls whose `controls` points at `count` (1)
    // live v4l2_ext_control structs; `ctrl` outlives the call.
    unsafe { ioctl(fd, request, &mut ctrls)? };
    // SAFETY: for an INTEGER64 control the kernel fills `value64`.
    Ok(unsafe { ctrl.__bindgen_anon_1.value64 })
}

pub fn g_ext_ctrl_64(fd: RawFd, id: u32) -> io::Result<i64> {
    ext_ctrl_64(fd, id, None)
}

pub fn s_ext_ctrl_64(fd: RawFd, id: u32, value: i64) -> io::Result<()> {
    ext_ctrl_64(fd, id, Some(value)).map(|_| ())
}

/// Waits until `fd` is readable or reports an error, at most `timeout_ms`. `Ok(None)`: the time
/// ran out; `Ok(Some(revents))` otherwise.
pub fn poll_in(fd: RawFd, timeout_ms: i32) -> io::Result<Option<i16>> {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, count 1.
    let n = unsafe { libc::poll(&mut pfd, 1, timeout_ms) };
    match n {
        -1 => Err(io::Error::last_os_error()),
        0 => Ok(None),
        _ => Ok(Some(pfd.revents)),
    }
}

/// A NUL-terminated C string field (driver, card, control names) as text.
pub fn c_text(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).trim().to_string()
}

/// The same for `c_char` arrays (bindgen's type for some name fields).
pub fn c_chars(chars: &[std::os::raw::c_char]) -> String {
    let bytes: Vec<u8> = chars.iter().map(|&c| c as u8).collect();
    c_text(&bytes)
}

/// The device went away: unplugged, unbound, or (vivid) its `disconnect` button pressed. The
/// V4L2 core answers every ioctl on an unregistered node with ENODEV.
pub fn is_gone(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(libc::ENODEV) | Some(libc::ENXIO))
}

pub use crate::rig::camera::pixels::{fourcc_text, parse_fourcc};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourcc_round_trips_with_padding_and_big_endian_flag() {
        for text in ["YUYV", "GREY", "Y16", "Y10", "BA81", "MJPG", "Y16-BE"] {
            let code = parse_fourcc(text).unwrap();
            assert_eq!(fourcc_text(code), text);
        }
        assert_eq!(parse_fourcc("YUYV"), Some(0x5659_5559));
        assert_eq!(parse_fourcc("Y16"), Some(u32::from_le_bytes(*b"Y16 ")));
        assert_eq!(parse_fourcc(""), None);
        assert_eq!(parse_fourcc("TOOLONG"), None);
        assert_eq!(parse_fourcc("a\u{e9}"), None);
    }

    #[test]
    fn c_strings_stop_at_nul() {
        assert_eq!(c_text(b"vivid\0\0junk"), "vivid");
        assert_eq!(c_text(b"full"), "full");
    }
}
