//! V4L2 controls: enumeration with our own QUERY_EXT_CTRL loop, names as `v4l2-ctl` prints
//! them, and single-control reads and writes (VIDIOC_G_CTRL / S_CTRL, or the extended API for
//! 64-bit controls).
//!
//! The `v4l` crate's `query_controls` panics on a control type it does not know (vivid alone
//! has string, array, area and 64-bit ones) and its `set_controls` sends the wrong size for
//! integer controls; here every type is described by its number, and only the types that hold
//! one integer value are read or written.

use std::io;
use std::os::fd::RawFd;

use serde::Serialize;

use super::sys::{self, raw};

pub const CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
pub const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
pub const CID_EXPOSURE: u32 = 0x0098_0911;
pub const CID_AUTOGAIN: u32 = 0x0098_0912;
pub const CID_GAIN: u32 = 0x0098_0913;
pub const CID_AUTO_WHITE_BALANCE: u32 = 0x0098_090c;
/// `V4L2_EXPOSURE_MANUAL`: the value of EXPOSURE_AUTO that turns automatic exposure off.
pub const EXPOSURE_MANUAL: i64 = 1;

/// One control as the driver describes it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlInfo {
    /// The name as `v4l2-ctl -l` prints it (`gain_automatic`): what `controls` keys match.
    pub name: String,
    /// The driver's own label (`Gain, Automatic`).
    pub label: String,
    pub id: u32,
    /// `int`, `bool`, `menu`, `button`, `int64`, `string`, `bitmask`, `intmenu`, `u8`, `u16`,
    /// `u32`, `area`, or `type 0x...` for one this backend does not know.
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(skip)]
    pub type_code: u32,
    pub minimum: i64,
    pub maximum: i64,
    pub step: u64,
    pub default: i64,
    /// The current value, for controls that hold one integer and can be read.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub current: Option<i64>,
    /// Why `current` is absent where a value was expected (the read failed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub read_error: Option<String>,
    pub flags: Vec<&'static str>,
    #[serde(skip)]
    pub flag_bits: u32,
    /// Array controls: their dimensions (`[8, 16]`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub dims: Vec<u32>,
    /// Menu and integer-menu controls: the valid indices and their labels.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub menu: Vec<MenuItem>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MenuItem {
    pub index: u32,
    pub label: String,
}

impl ControlInfo {
    /// Holds one integer value (readable with G_CTRL or, for 64-bit ones, G_EXT_CTRLS).
    pub fn is_scalar(&self) -> bool {
        matches!(
            self.type_code,
            raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER
                | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BOOLEAN
                | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_MENU
                | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER64
                | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK
                | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER_MENU
        ) && self.dims.is_empty()
    }
    pub fn is_button(&self) -> bool {
        self.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BUTTON
    }
    pub fn has_flag(&self, bit: u32) -> bool {
        self.flag_bits & bit != 0
    }
    pub fn readable(&self) -> bool {
        self.is_scalar() && !self.has_flag(raw::V4L2_CTRL_FLAG_WRITE_ONLY)
    }
    /// `gain (0x00980913, int 0..255)`.
    pub fn describe(&self) -> String {
        format!(
            "{} (0x{:08x}, {} {}..{})",
            self.name, self.id, self.kind, self.minimum, self.maximum
        )
    }
}

pub use crate::rig::camera::control_name as normalize_name;

pub fn type_name(code: u32) -> String {
    match code {
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER => "int".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BOOLEAN => "bool".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_MENU => "menu".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BUTTON => "button".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER64 => "int64".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_CTRL_CLASS => "class".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_STRING => "string".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK => "bitmask".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER_MENU => "intmenu".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_U8 => "u8".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_U16 => "u16".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_U32 => "u32".into(),
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_AREA => "area".into(),
        other => format!("type 0x{other:x}"),
    }
}

fn flag_names(bits: u32) -> Vec<&'static str> {
    const NAMES: [(u32, &str); 12] = [
        (raw::V4L2_CTRL_FLAG_DISABLED, "disabled"),
        (raw::V4L2_CTRL_FLAG_GRABBED, "grabbed"),
        (raw::V4L2_CTRL_FLAG_READ_ONLY, "read-only"),
        (raw::V4L2_CTRL_FLAG_UPDATE, "update"),
        (raw::V4L2_CTRL_FLAG_INACTIVE, "inactive"),
        (raw::V4L2_CTRL_FLAG_SLIDER, "slider"),
        (raw::V4L2_CTRL_FLAG_WRITE_ONLY, "write-only"),
        (raw::V4L2_CTRL_FLAG_VOLATILE, "volatile"),
        (raw::V4L2_CTRL_FLAG_HAS_PAYLOAD, "has-payload"),
        (raw::V4L2_CTRL_FLAG_EXECUTE_ON_WRITE, "execute-on-write"),
        (raw::V4L2_CTRL_FLAG_MODIFY_LAYOUT, "modify-layout"),
        (raw::V4L2_CTRL_FLAG_DYNAMIC_ARRAY, "dynamic-array"),
    ];
    NAMES
        .iter()
        .filter(|(bit, _)| bits & bit != 0)
        .map(|&(_, name)| name)
        .collect()
}

/// Every control the device offers (class headings and disabled ones left out), with its
/// current value where it holds one integer. Uses QUERY_EXT_CTRL (64-bit ranges, array
/// dimensions) and falls back to QUERYCTRL on drivers that predate it.
pub fn enumerate(fd: RawFd) -> io::Result<Vec<ControlInfo>> {
    let next = raw::V4L2_CTRL_FLAG_NEXT_CTRL | raw::V4L2_CTRL_FLAG_NEXT_COMPOUND;
    let mut out = Vec::new();
    let mut id = 0u32;
    // A driver that keeps answering (a broken NEXT_CTRL chain) must not loop forever.
    for _ in 0..4096 {
        let mut q: raw::v4l2_query_ext_ctrl = sys::zeroed();
        q.id = id | next;
        match sys::query_ext_ctrl(fd, &mut q) {
            Ok(()) => {}
            // The end of the list.
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => return Ok(out),
            Err(e) if e.raw_os_error() == Some(libc::ENOTTY) && out.is_empty() => {
                return enumerate_legacy(fd)
            }
            Err(e) => return Err(e),
        }
        if q.id <= id && id != 0 {
            return Ok(out);
        }
        id = q.id;
        let dims = q.dims[..(q.nr_of_dims as usize).min(4)].to_vec();
        if let Some(c) = describe(
            fd,
            q.id,
            q.type_,
            &sys::c_chars(&q.name),
            q.minimum,
            q.maximum,
            q.step,
            q.default_value,
            q.flags,
            dims,
        ) {
            out.push(c);
        }
    }
    Ok(out)
}

fn enumerate_legacy(fd: RawFd) -> io::Result<Vec<ControlInfo>> {
    let mut out = Vec::new();
    let mut id = 0u32;
    for _ in 0..4096 {
        let mut q: raw::v4l2_queryctrl = sys::zeroed();
        q.id = id | raw::V4L2_CTRL_FLAG_NEXT_CTRL;
        match sys::queryctrl(fd, &mut q) {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => return Ok(out),
            Err(e) => return Err(e),
        }
        if q.id <= id && id != 0 {
            return Ok(out);
        }
        id = q.id;
        if let Some(c) = describe(
            fd,
            q.id,
            q.type_,
            &sys::c_text(&q.name),
            q.minimum.into(),
            q.maximum.into(),
            q.step.max(0) as u64,
            q.default_value.into(),
            q.flags,
            Vec::new(),
        ) {
            out.push(c);
        }
    }
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn describe(
    fd: RawFd,
    id: u32,
    type_code: u32,
    label: &str,
    minimum: i64,
    maximum: i64,
    step: u64,
    default: i64,
    flag_bits: u32,
    dims: Vec<u32>,
) -> Option<ControlInfo> {
    if type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_CTRL_CLASS
        || flag_bits & raw::V4L2_CTRL_FLAG_DISABLED != 0
    {
        return None;
    }
    let mut c = ControlInfo {
        name: normalize_name(label),
        label: label.to_string(),
        id,
        kind: type_name(type_code),
        type_code,
        minimum,
        maximum,
        step,
        default,
        current: None,
        read_error: None,
        flags: flag_names(flag_bits),
        flag_bits,
        dims,
        menu: Vec::new(),
    };
    if c.readable() {
        match read(fd, &c) {
            Ok(v) => c.current = Some(v),
            Err(e) => c.read_error = Some(e.to_string()),
        }
    }
    if matches!(
        type_code,
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_MENU | raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER_MENU
    ) {
        c.menu = menu_items(fd, &c);
    }
    Some(c)
}

/// The valid entries of a menu control (indices with gaps are skipped, as the API allows).
fn menu_items(fd: RawFd, c: &ControlInfo) -> Vec<MenuItem> {
    let (Ok(lo), Ok(hi)) = (u32::try_from(c.minimum), u32::try_from(c.maximum)) else {
        return Vec::new();
    };
    // A bogus range must not cost millions of ioctls.
    let hi = hi.min(lo.saturating_add(1023));
    let mut out = Vec::new();
    for index in lo..=hi {
        let mut m: raw::v4l2_querymenu = sys::zeroed();
        m.id = c.id;
        m.index = index;
        if sys::querymenu(fd, &mut m).is_ok() {
            let label = if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER_MENU {
                // SAFETY: integer menus fill `value`.
                unsafe { m.__bindgen_anon_1.value }.to_string()
            } else {
                // SAFETY: text menus fill `name`.
                sys::c_text(&unsafe { m.__bindgen_anon_1.name })
            };
            out.push(MenuItem { index, label });
        }
    }
    out
}

/// The control's current value (`is_scalar` controls only).
pub fn read(fd: RawFd, c: &ControlInfo) -> io::Result<i64> {
    if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER64 {
        return sys::g_ext_ctrl_64(fd, c.id);
    }
    let mut ctrl: raw::v4l2_control = sys::zeroed();
    ctrl.id = c.id;
    sys::g_ctrl(fd, &mut ctrl)?;
    Ok(
        if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK {
            // A bitmask is a u32 carried in the s32 field.
            i64::from(ctrl.value as u32)
        } else {
            i64::from(ctrl.value)
        },
    )
}

/// Why `value` cannot be sent to `c` at all (not the driver's range check, which it does
/// itself by clamping or refusing).
pub fn unsettable_reason(c: &ControlInfo, value: i64) -> Option<String> {
    if c.has_flag(raw::V4L2_CTRL_FLAG_READ_ONLY) {
        return Some("the control is read-only".into());
    }
    if !(c.is_scalar() || c.is_button()) {
        return Some(format!(
            "a {} control cannot be set from one integer",
            c.kind
        ));
    }
    let fits = match c.type_code {
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER64 => true,
        raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK => u32::try_from(value).is_ok(),
        _ => i32::try_from(value).is_ok(),
    };
    (!fits).then(|| {
        format!(
            "{value} does not fit the control's {}-bit value",
            if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK {
                "unsigned 32"
            } else {
                "32"
            }
        )
    })
}

/// Writes `value` (check `unsettable_reason` first).
pub fn write(fd: RawFd, c: &ControlInfo, value: i64) -> io::Result<()> {
    if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_INTEGER64 {
        return sys::s_ext_ctrl_64(fd, c.id, value);
    }
    let mut ctrl: raw::v4l2_control = sys::zeroed();
    ctrl.id = c.id;
    ctrl.value = if c.type_code == raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK {
        (value as u32) as i32
    } else {
        value as i32
    };
    sys::s_ctrl(fd, &mut ctrl)
}

/// Finds a control by a user's key: its `v4l2-ctl` name in any case and punctuation, or its
/// id in hex (`0x00980913`).
pub fn find<'a>(controls: &'a [ControlInfo], key: &str) -> Option<&'a ControlInfo> {
    if let Some(hex) = key.strip_prefix("0x").or_else(|| key.strip_prefix("0X")) {
        let id = u32::from_str_radix(hex, 16).ok()?;
        return controls.iter().find(|c| c.id == id);
    }
    let want = normalize_name(key);
    controls.iter().find(|c| c.name == want)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn control(name: &str, id: u32, type_code: u32, flag_bits: u32) -> ControlInfo {
        ControlInfo {
            name: name.into(),
            label: name.into(),
            id,
            kind: type_name(type_code),
            type_code,
            minimum: 0,
            maximum: 255,
            step: 1,
            default: 0,
            current: None,
            read_error: None,
            flags: flag_names(flag_bits),
            flag_bits,
            dims: Vec::new(),
            menu: Vec::new(),
        }
    }

    #[test]
    fn finds_by_any_spelling_or_hex_id() {
        let cs = vec![
            control(
                "gain_automatic",
                CID_AUTOGAIN,
                2,
                raw::V4L2_CTRL_FLAG_UPDATE,
            ),
            control("gain", CID_GAIN, 1, 0),
        ];
        assert_eq!(
            find(&cs, "Gain Automatic").map(|c| c.id),
            Some(CID_AUTOGAIN)
        );
        assert_eq!(find(&cs, "GAIN").map(|c| c.id), Some(CID_GAIN));
        assert_eq!(find(&cs, "0x00980913").map(|c| c.id), Some(CID_GAIN));
        assert!(find(&cs, "exposure").is_none());
        assert!(find(&cs, "0xzz").is_none());
        assert_eq!(cs[0].flags, vec!["update"]);
    }

    #[test]
    fn only_single_integer_controls_are_set() {
        let int = control("gain", CID_GAIN, 1, 0);
        assert!(unsettable_reason(&int, 100).is_none());
        assert!(unsettable_reason(&int, 1 << 40).is_some());
        let ro = control("ro", 1, 1, raw::V4L2_CTRL_FLAG_READ_ONLY);
        assert!(unsettable_reason(&ro, 1).unwrap().contains("read-only"));
        let string = control("string", 2, raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_STRING, 0);
        assert!(unsettable_reason(&string, 1).unwrap().contains("string"));
        let unknown = control("h264", 3, 0x200, 0);
        assert_eq!(unknown.kind, "type 0x200");
        assert!(unsettable_reason(&unknown, 1).is_some());
        let button = control(
            "disconnect",
            4,
            raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BUTTON,
            raw::V4L2_CTRL_FLAG_WRITE_ONLY,
        );
        assert!(unsettable_reason(&button, 1).is_none());
        assert!(!button.readable());
        let bits = control("bitmask", 5, raw::v4l2_ctrl_type_V4L2_CTRL_TYPE_BITMASK, 0);
        assert!(unsettable_reason(&bits, 0x8000_0000).is_none());
        assert!(unsettable_reason(&bits, -1).is_some());
    }
}
