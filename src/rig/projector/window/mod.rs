//! The real projector: a borderless full-screen window (winit + wgpu) on a chosen monitor that
//! shows each pattern pixel-exactly and records when it was presented.
//!
//! What "pixel-exact" takes, and where each piece lives:
//! - the window is placed by explicit position and size on the monitor, not only by a
//!   fullscreen request (without a window manager that request only moves the window), with no
//!   decorations and the cursor hidden; the surface is reconfigured on every resize;
//! - the surface format is a plain 8-bit UNORM one: an sRGB surface would re-encode every drive
//!   value (10 → 56), so one is refused unless `allow_srgb` is set ([`gpu::choose_surface_format`]);
//! - patterns are uploaded once into GPU textures and drawn by exact texel fetch (`textureLoad`,
//!   no sampler, no filtering); a pattern of another size than the monitor is an error unless a
//!   placement is asked for ([`resolve_placement`]); there is never any scaling;
//! - a switch is one render pass with one draw — no copy and no upload ([`RenderStats`] counts
//!   them so the benchmark can show it).
//!
//! Threads: winit's event loop lives on one thread for the life of the process (it can be built
//! only once per process). [`run_host`] runs it on the calling thread — the binary's main thread
//! — and runs the session's work on a second thread, which talks to the loop through a
//! [`WindowHost`] (an event-loop proxy plus reply channels). A window stays up until it is
//! closed or the host exits, so the daemon can keep it between sessions.
//!
//! The logic that needs no display (monitor choice, placement, pacing, settings) is always
//! compiled and unit-tested; the winit/wgpu part needs cargo feature `window` (default on).
//! Without it, [`run_host`] returns [`DeviceError::Unsupported`].

#[cfg(feature = "window")]
pub mod gpu;
#[cfg(feature = "window")]
mod host;

#[cfg(feature = "window")]
pub use host::{current_host, run_host, WindowHost, WindowProjector};

use serde::{Deserialize, Serialize};

use crate::rig::DeviceError;

/// A key pressed in a projector window, for `skinrig project`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyAction {
    Next,
    Previous,
    Quit,
}

/// Which monitor the window goes on: its index in `skinrig monitors`, or its name.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum MonitorSelector {
    Index(usize),
    Name(String),
}

impl Default for MonitorSelector {
    fn default() -> Self {
        MonitorSelector::Index(0)
    }
}

impl std::fmt::Display for MonitorSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MonitorSelector::Index(i) => write!(f, "monitor {i}"),
            MonitorSelector::Name(n) => write!(f, "monitor '{n}'"),
        }
    }
}

impl std::str::FromStr for MonitorSelector {
    type Err = std::convert::Infallible;
    /// A number is an index; anything else a name.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s.trim().parse::<usize>() {
            Ok(i) => MonitorSelector::Index(i),
            Err(_) => MonitorSelector::Name(s.trim().to_string()),
        })
    }
}

/// Where a pattern that is smaller than the monitor goes. Larger is always an error.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// The pattern must have the monitor's size exactly; anything else is an error.
    #[default]
    Exact,
    /// Centred, the rest black; an odd remainder puts the extra black pixel right/bottom.
    Centre,
    /// Top-left corner at `offset_px`, the rest black.
    Offset,
}

/// Which graphics API wgpu uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GpuBackend {
    /// Vulkan where it works, else OpenGL (ES); `WGPU_BACKEND` may narrow it.
    #[default]
    Auto,
    Vulkan,
    /// OpenGL / GLES through EGL.
    Gl,
}

/// The `[rig.window]` table: the projector window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowSettings {
    /// Index (see `skinrig monitors`) or name of the projector's monitor.
    pub monitor: MonitorSelector,
    pub placement: Placement,
    /// Top-left of the pattern on the monitor for `placement = "offset"`, px.
    pub offset_px: [u32; 2],
    pub backend: GpuBackend,
    /// Run on a surface that only offers sRGB formats (its transfer function then changes
    /// every drive value: measurements are only valid with a matching gamma calibration).
    pub allow_srgb: bool,
    /// Presentation rate on displays that report no refresh rate (Xvfb, some dummy outputs),
    /// Hz. A display with a refresh rate is paced by vsync instead.
    pub pace_hz: f64,
    /// How long to wait for the window to open, ms.
    pub open_timeout_ms: f64,
    /// How long one show (pace, draw, present) may take before it is a device timeout, ms.
    pub show_timeout_ms: f64,
}

impl Default for WindowSettings {
    fn default() -> Self {
        Self {
            monitor: MonitorSelector::default(),
            placement: Placement::default(),
            offset_px: [0, 0],
            backend: GpuBackend::default(),
            allow_srgb: false,
            pace_hz: 60.0,
            open_timeout_ms: 20_000.0,
            show_timeout_ms: 5_000.0,
        }
    }
}

impl WindowSettings {
    /// Checks ranges; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !self.pace_hz.is_finite() || self.pace_hz <= 0.0 || self.pace_hz > 10_000.0 {
            return Err(format!(
                "rig.window.pace_hz must be in (0, 10000] Hz, got {}",
                crate::num::Num(self.pace_hz)
            ));
        }
        for (key, v) in [
            ("rig.window.open_timeout_ms", self.open_timeout_ms),
            ("rig.window.show_timeout_ms", self.show_timeout_ms),
        ] {
            if !v.is_finite() || v <= 0.0 {
                return Err(format!("{key} must be > 0 ms, got {}", crate::num::Num(v)));
            }
        }
        if let MonitorSelector::Name(n) = &self.monitor {
            if n.is_empty() {
                return Err("rig.window.monitor: an empty name selects nothing".into());
            }
        }
        Ok(())
    }
}

/// One monitor as the window system reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MonitorInfo {
    pub index: usize,
    pub name: String,
    /// Top-left on the desktop, px.
    pub x: i32,
    pub y: i32,
    pub width: u32,
    pub height: u32,
    /// `None` where the display reports none (Xvfb).
    pub refresh_hz: Option<f64>,
    pub scale_factor: f64,
}

impl std::fmt::Display for MonitorInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let rate = match self.refresh_hz {
            Some(hz) => format!("{hz:.3} Hz"),
            None => "no refresh rate".into(),
        };
        write!(
            f,
            "{}  {:<12} {}x{} at {},{}  {}",
            self.index, self.name, self.width, self.height, self.x, self.y, rate
        )?;
        if (self.scale_factor - 1.0).abs() > 1e-9 {
            write!(f, "  scale {}", self.scale_factor)?;
        }
        Ok(())
    }
}

/// The monitor `selector` names, or an error listing what there is.
pub fn select_monitor(
    monitors: &[MonitorInfo],
    selector: &MonitorSelector,
) -> Result<MonitorInfo, DeviceError> {
    let found = match selector {
        MonitorSelector::Index(i) => monitors.iter().find(|m| m.index == *i),
        MonitorSelector::Name(n) => monitors.iter().find(|m| &m.name == n),
    };
    found.cloned().ok_or_else(|| {
        let list = if monitors.is_empty() {
            "the window system reports no monitor".to_string()
        } else {
            monitors
                .iter()
                .map(|m| format!("{} '{}' {}x{}", m.index, m.name, m.width, m.height))
                .collect::<Vec<_>>()
                .join(", ")
        };
        DeviceError::Failed {
            device: "projector window".into(),
            reason: format!("no {selector}; monitors: {list}"),
        }
    })
}

/// Top-left of a `pattern` (w, h) on a `monitor` (w, h), or why it can't be shown.
pub fn resolve_placement(
    pattern: (u32, u32),
    monitor: (u32, u32),
    placement: Placement,
    offset_px: [u32; 2],
) -> Result<(u32, u32), String> {
    let (pw, ph) = pattern;
    let (mw, mh) = monitor;
    if pw == 0 || ph == 0 {
        return Err(format!("pattern is {pw}x{ph}: nothing to show"));
    }
    if pw > mw || ph > mh {
        return Err(format!(
            "pattern is {pw}x{ph} but the monitor is {mw}x{mh}: skinrig never scales; \
             render the set at the monitor's resolution"
        ));
    }
    match placement {
        Placement::Exact if (pw, ph) == (mw, mh) => Ok((0, 0)),
        Placement::Exact => Err(format!(
            "pattern is {pw}x{ph} but the monitor is {mw}x{mh}: render the set at the \
             monitor's resolution, or place it (rig.window.placement, `project --placement`: \
             centre or offset)"
        )),
        Placement::Centre => Ok(((mw - pw) / 2, (mh - ph) / 2)),
        Placement::Offset => {
            let [x, y] = offset_px;
            if u64::from(x) + u64::from(pw) > u64::from(mw)
                || u64::from(y) + u64::from(ph) > u64::from(mh)
            {
                Err(format!(
                    "pattern {pw}x{ph} at offset {x},{y} runs off the {mw}x{mh} monitor"
                ))
            } else {
                Ok((x, y))
            }
        }
    }
}

/// When the next frame may be presented on a display without vsync: no sooner than one period
/// after the last. Pure, so the pacing rule is tested without a display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacer {
    period_ns: u64,
    last_ns: Option<u64>,
}

impl Pacer {
    /// `None` rate: no pacing (vsync does it).
    pub fn new(rate_hz: Option<f64>) -> Self {
        let period_ns = rate_hz
            .filter(|hz| hz.is_finite() && *hz > 0.0)
            .map(|hz| (1e9 / hz).round() as u64)
            .unwrap_or(0);
        Self {
            period_ns,
            last_ns: None,
        }
    }

    /// The time to present at, given `now_ns`.
    pub fn next_slot(&self, now_ns: u64) -> u64 {
        match self.last_ns {
            Some(last) if self.period_ns > 0 => now_ns.max(last.saturating_add(self.period_ns)),
            _ => now_ns,
        }
    }

    /// Records a presentation.
    pub fn presented(&mut self, at_ns: u64) {
        self.last_ns = Some(at_ns);
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
}

/// What the window's renderer has done: the benchmark shows uploads stay flat while it
/// switches patterns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RenderStats {
    /// Texture uploads (one per pattern per `upload`).
    pub texture_uploads: u64,
    pub uploaded_bytes: u64,
    /// Draws presented.
    pub draws: u64,
}

#[cfg(not(feature = "window"))]
mod unsupported {
    use super::*;

    /// Without cargo feature `window` there is no window host.
    pub fn run_host<R: Send + 'static>(
        _work: impl FnOnce(WindowHost) -> R + Send + 'static,
    ) -> Result<R, DeviceError> {
        Err(unsupported())
    }

    /// Never exists in a build without cargo feature `window`.
    pub fn current_host() -> Option<WindowHost> {
        None
    }

    /// The handle type of builds with the window; never constructed in this build.
    #[derive(Debug, Clone)]
    pub struct WindowHost {
        _never: std::convert::Infallible,
    }

    impl WindowHost {
        /// Unsupported in this build.
        pub fn monitors(&self) -> Result<Vec<MonitorInfo>, DeviceError> {
            Err(unsupported())
        }
    }

    pub(crate) fn unsupported() -> DeviceError {
        DeviceError::Unsupported {
            backend: "window projector".into(),
            feature: "window".into(),
        }
    }
}
#[cfg(not(feature = "window"))]
pub use unsupported::{current_host, run_host, WindowHost};

#[cfg(test)]
mod tests {
    use super::*;

    fn monitors() -> Vec<MonitorInfo> {
        vec![
            MonitorInfo {
                index: 0,
                name: "DP-1".into(),
                x: 0,
                y: 0,
                width: 2560,
                height: 1440,
                refresh_hz: Some(59.951),
                scale_factor: 1.0,
            },
            MonitorInfo {
                index: 1,
                name: "HDMI-1".into(),
                x: 2560,
                y: 0,
                width: 1920,
                height: 1080,
                refresh_hz: None,
                scale_factor: 1.0,
            },
        ]
    }

    #[test]
    fn selector_parses_index_or_name() {
        assert_eq!(
            "1".parse::<MonitorSelector>(),
            Ok(MonitorSelector::Index(1))
        );
        assert_eq!(
            "HDMI-1".parse::<MonitorSelector>(),
            Ok(MonitorSelector::Name("HDMI-1".into()))
        );
        #[derive(Deserialize)]
        struct T {
            m: MonitorSelector,
        }
        let t: T = toml::from_str("m = 2").unwrap();
        assert_eq!(t.m, MonitorSelector::Index(2));
        let t: T = toml::from_str("m = \"DP-1\"").unwrap();
        assert_eq!(t.m, MonitorSelector::Name("DP-1".into()));
    }

    #[test]
    fn select_by_index_and_name_and_explain_misses() {
        let m = monitors();
        assert_eq!(
            select_monitor(&m, &MonitorSelector::Index(1)).unwrap().name,
            "HDMI-1"
        );
        assert_eq!(
            select_monitor(&m, &MonitorSelector::Name("DP-1".into()))
                .unwrap()
                .index,
            0
        );
        let e = select_monitor(&m, &MonitorSelector::Name("VGA-1".into()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no monitor 'VGA-1'"), "{e}");
        assert!(e.contains("1 'HDMI-1' 1920x1080"), "{e}");
        let e = select_monitor(&[], &MonitorSelector::Index(0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("reports no monitor"), "{e}");
    }

    #[test]
    fn placement_never_scales() {
        assert_eq!(
            resolve_placement((1920, 1080), (1920, 1080), Placement::Exact, [0, 0]),
            Ok((0, 0))
        );
        let e = resolve_placement((1280, 720), (1920, 1080), Placement::Exact, [0, 0]).unwrap_err();
        assert!(e.contains("placement"), "{e}");
        assert_eq!(
            resolve_placement((1281, 721), (1920, 1080), Placement::Centre, [0, 0]),
            Ok((319, 179))
        );
        assert_eq!(
            resolve_placement((100, 100), (1920, 1080), Placement::Offset, [1820, 980]),
            Ok((1820, 980))
        );
        assert!(resolve_placement((100, 100), (1920, 1080), Placement::Offset, [1821, 0]).is_err());
        for p in [Placement::Exact, Placement::Centre, Placement::Offset] {
            let e = resolve_placement((3840, 2160), (1920, 1080), p, [0, 0]).unwrap_err();
            assert!(e.contains("never scales"), "{e}");
        }
        assert!(resolve_placement((0, 10), (1920, 1080), Placement::Centre, [0, 0]).is_err());
    }

    #[test]
    fn pacer_spaces_frames_by_the_period() {
        let mut p = Pacer::new(Some(50.0));
        assert_eq!(p.period_ns(), 20_000_000);
        assert_eq!(p.next_slot(1_000), 1_000);
        p.presented(1_000);
        assert_eq!(p.next_slot(5_000_000), 20_001_000);
        assert_eq!(p.next_slot(30_000_000), 30_000_000);
        let mut free = Pacer::new(None);
        free.presented(10);
        assert_eq!(free.next_slot(11), 11);
        assert_eq!(Pacer::new(Some(f64::NAN)).period_ns(), 0);
    }

    #[test]
    fn settings_validate_and_parse() {
        WindowSettings::default().validate().unwrap();
        let s: WindowSettings =
            toml::from_str("monitor = \"HDMI-1\"\nplacement = \"centre\"\nbackend = \"gl\"")
                .unwrap();
        assert_eq!(s.placement, Placement::Centre);
        assert_eq!(s.backend, GpuBackend::Gl);
        let bad = WindowSettings {
            pace_hz: 0.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("pace_hz"));
        assert!(toml::from_str::<WindowSettings>("monitr = 1").is_err());
    }
}
