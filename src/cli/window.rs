//! `skinrig monitors` and `skinrig project`: the projector window by hand (focusing and aiming
//! the rig), and the wrapper that runs window sessions with winit's event loop on the main
//! thread.

// Without the window the commands only return "unsupported"; their imports and helpers idle.
#![cfg_attr(not(feature = "window"), allow(unused_imports, dead_code))]

use std::sync::mpsc::{channel, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use skinrig::pattern::PatternSet;
use skinrig::rig::projector::rasterise;
use skinrig::rig::projector::window::{
    run_host, GpuBackend, MonitorSelector, Placement, WindowSettings,
};
use skinrig::rig::{PatternRaster, Projector, SystemClock};

/// Runs `work` with the window host up when `needed`, else directly.
pub fn with_host<R: Send + 'static>(
    needed: bool,
    work: impl FnOnce() -> anyhow::Result<R> + Send + 'static,
) -> anyhow::Result<R> {
    if needed {
        run_host(move |_host| work()).context("projector window")?
    } else {
        work()
    }
}

#[derive(Debug, Args)]
pub struct MonitorsArgs {
    /// Print JSON instead of one line per monitor.
    #[arg(long)]
    pub json: bool,
}

pub fn monitors(a: MonitorsArgs) -> anyhow::Result<()> {
    let list = run_host(|host| host.monitors())
        .context("listing monitors")?
        .context("listing monitors")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&list)?);
    } else {
        if list.is_empty() {
            println!("no monitor reported by the window system");
        }
        for m in &list {
            println!("{m}");
        }
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct ProjectArgs {
    /// Shipped set name (`skinrig patterns list`) or a pattern-set TOML file.
    pub set: String,
    /// Monitor index (`skinrig monitors`) or name.
    #[arg(long, default_value = "0")]
    pub monitor: MonitorSelector,
    /// Advance automatically at this rate, patterns per second. Default: step with the keys
    /// (→/Space next, ← previous, Esc/q quit).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Stop after this many shows (default: run until Esc/q, or once through the set with
    /// --rate and --once).
    #[arg(long)]
    pub count: Option<usize>,
    /// With --rate: show the set once and exit.
    #[arg(long)]
    pub once: bool,
    /// Graphics API: auto, vulkan or gl.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendArg,
    /// Allow an sRGB-only surface (values are then re-encoded).
    #[arg(long)]
    pub allow_srgb: bool,
    /// Presentation rate where the display reports no refresh rate (Xvfb), Hz.
    #[arg(long, default_value_t = 60.0)]
    pub pace_hz: f64,
    /// Check the display path: show every pattern once, grab the monitor's area from the X
    /// server after --settle-ms and compare it with the pattern on every pixel; exit non-zero
    /// on any difference (needs cargo feature `screen`).
    #[arg(long)]
    pub verify: bool,
    /// With --verify: also check that every pixel of the X screen outside this monitor is black
    /// (a test of window placement on a multi-monitor server with nothing else on it).
    #[arg(long, requires = "verify")]
    pub expect_black_outside: bool,
    /// With --verify: wait after "presented" before grabbing, ms.
    #[arg(long, default_value_t = 30.0)]
    pub settle_ms: f64,
    /// Rasterise the set at this size instead of the monitor's (then --placement says where it
    /// goes; skinrig never scales).
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    pub size: Option<(u32, u32)>,
    /// Where a set smaller than the monitor goes: exact (sizes must match), centre, offset.
    #[arg(long, value_enum, default_value = "exact")]
    pub placement: PlacementArg,
    /// Top-left of the pattern for --placement offset, px.
    #[arg(long, value_name = "X,Y", value_parser = parse_offset, default_value = "0,0")]
    pub offset: [u32; 2],
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PlacementArg {
    Exact,
    Centre,
    Offset,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}' is not WxH (e.g. 1280x720)"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<u32>()
            .ok()
            .filter(|n| *n > 0)
            .ok_or_else(|| format!("'{s}': sizes are positive whole pixels"))
    };
    Ok((p(w)?, p(h)?))
}

fn parse_offset(s: &str) -> Result<[u32; 2], String> {
    let (x, y) = s
        .split_once(',')
        .ok_or_else(|| format!("'{s}' is not X,Y (e.g. 100,50)"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|_| format!("'{s}': offsets are whole pixels ≥ 0"))
    };
    Ok([p(x)?, p(y)?])
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum BackendArg {
    Auto,
    Vulkan,
    Gl,
}

impl From<BackendArg> for GpuBackend {
    fn from(b: BackendArg) -> Self {
        match b {
            BackendArg::Auto => GpuBackend::Auto,
            BackendArg::Vulkan => GpuBackend::Vulkan,
            BackendArg::Gl => GpuBackend::Gl,
        }
    }
}

impl ProjectArgs {
    pub fn window_settings(&self) -> WindowSettings {
        WindowSettings {
            monitor: self.monitor.clone(),
            placement: match self.placement {
                PlacementArg::Exact => Placement::Exact,
                PlacementArg::Centre => Placement::Centre,
                PlacementArg::Offset => Placement::Offset,
            },
            offset_px: self.offset,
            backend: self.backend.into(),
            allow_srgb: self.allow_srgb,
            pace_hz: self.pace_hz,
            ..WindowSettings::default()
        }
    }
}

#[cfg(feature = "window")]
pub fn project(a: ProjectArgs) -> anyhow::Result<()> {
    if let Some(r) = a.rate {
        anyhow::ensure!(
            r.is_finite() && r > 0.0,
            "--rate must be a positive number of patterns per second, got {}",
            skinrig::num::Num(r)
        );
    }
    let set = PatternSet::resolve(&a.set)?;
    anyhow::ensure!(
        !set.patterns.is_empty(),
        "pattern set '{}' is empty",
        set.name
    );
    let settings = a.window_settings();
    if a.verify {
        return run_host(move |host| verify(&host, &settings, &set, &a))
            .context("projector window")?;
    }
    run_host(move |host| -> anyhow::Result<()> {
        let (keys_tx, keys) = channel();
        let clock = Arc::new(SystemClock::new());
        let mut window = host.open_projector(&settings, clock, Some(keys_tx))?;
        let info = window.info();
        let (w, h) = a.size.unwrap_or((info.width, info.height));
        let rs = rasterise(&set, w, h);
        window.upload(&rs)?;
        eprintln!(
            "projecting '{}' ({} patterns at {}x{}) on {} [{} / {}, {}]",
            set.name,
            rs.len(),
            w,
            h,
            window.monitor().name,
            window.gpu().backend,
            window.gpu().adapter,
            window.gpu().surface_format
        );
        let limit = a.count.or(if a.once { Some(rs.len()) } else { None });
        let period = a.rate.map(|r| Duration::from_secs_f64(1.0 / r));
        let mut index = 0usize;
        let mut shown = 0usize;
        let mut next_at = Instant::now();
        loop {
            let p = window.show(index)?;
            shown += 1;
            tracing::info!(
                pattern = %rs[index].name,
                show_to_present_ms = (p.presented_ns.saturating_sub(p.submitted_ns)) as f64 / 1e6,
                "shown"
            );
            if limit.is_some_and(|n| shown >= n) {
                break;
            }
            let action = match period {
                Some(d) => {
                    next_at += d;
                    let wait = next_at.saturating_duration_since(Instant::now());
                    match keys.recv_timeout(wait) {
                        Ok(k) => Some(k),
                        Err(RecvTimeoutError::Timeout) => {
                            Some(skinrig::rig::projector::window::KeyAction::Next)
                        }
                        Err(RecvTimeoutError::Disconnected) => None,
                    }
                }
                None => keys.recv().ok(),
            };
            use skinrig::rig::projector::window::KeyAction;
            match action {
                Some(KeyAction::Next) => index = (index + 1) % rs.len(),
                Some(KeyAction::Previous) => index = (index + rs.len() - 1) % rs.len(),
                Some(KeyAction::Quit) | None => break,
            }
        }
        let stats = window.stats()?;
        eprintln!(
            "shown {shown} times; {} texture uploads in all ({} bytes), {} draws",
            stats.texture_uploads, stats.uploaded_bytes, stats.draws
        );
        Ok(())
    })
    .context("projector window")?
}

/// One pattern's comparison: how many pixels differ and the first that does.
#[cfg(feature = "window")]
struct Mismatch {
    pixels: usize,
    first: Option<(usize, usize, f32, u8)>,
}

#[cfg(feature = "window")]
fn compare(grab: &[f32], want: &[u8], width: usize) -> Mismatch {
    let mut m = Mismatch {
        pixels: 0,
        first: None,
    };
    for (i, (g, w)) in grab.iter().zip(want).enumerate() {
        if *g != f32::from(*w) {
            m.pixels += 1;
            if m.first.is_none() {
                m.first = Some((i % width, i / width, *g, *w));
            }
        }
    }
    m
}

#[cfg(all(feature = "window", feature = "screen"))]
fn verify(
    host: &skinrig::rig::projector::window::WindowHost,
    settings: &WindowSettings,
    set: &PatternSet,
    a: &ProjectArgs,
) -> anyhow::Result<()> {
    use skinrig::rig::camera::screen::{ScreenCamera, ScreenRect};
    use skinrig::rig::{Camera, Clock};
    anyhow::ensure!(
        a.settle_ms.is_finite() && a.settle_ms >= 0.0,
        "--settle-ms must be ≥ 0, got {}",
        skinrig::num::Num(a.settle_ms)
    );
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let mut window = host.open_projector(settings, clock.clone(), None)?;
    let info = window.info();
    let m = window.monitor().clone();
    let (w, h) = a.size.unwrap_or((info.width, info.height));
    let rs = rasterise(set, w, h);
    window.upload(&rs)?;
    // What the monitor must show: the pattern at its placement, black around it.
    let (ox, oy) = skinrig::rig::projector::window::resolve_placement(
        (w, h),
        (info.width, info.height),
        settings.placement,
        settings.offset_px,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    let composite = |r: &PatternRaster| -> Vec<u8> {
        let mw = info.width as usize;
        let mut out = vec![0u8; mw * info.height as usize];
        for (y, row) in r.data.chunks_exact(w as usize).enumerate() {
            let start = (y + oy as usize) * mw + ox as usize;
            out[start..start + row.len()].copy_from_slice(row);
        }
        out
    };
    let rect = ScreenRect {
        x: m.x,
        y: m.y,
        width: m.width,
        height: m.height,
    };
    let mut camera = ScreenCamera::open(None, rect, 1, clock.clone())?;
    let mut root = if a.expect_black_outside {
        Some(ScreenCamera::open(None, root_rect()?, 1, clock.clone())?)
    } else {
        None
    };
    let settle_ns = (a.settle_ms * 1e6) as u64;
    let mut failures = 0usize;
    for (k, r) in rs.iter().enumerate() {
        let p = window.show(k)?;
        clock.sleep_until_ns(p.presented_ns + settle_ns);
        camera.software_trigger()?;
        let frame = camera.receive(1_000_000_000)?;
        let mm = compare(frame.image.data(), &composite(r), info.width as usize);
        let mut outside = 0usize;
        if let Some(root) = root.as_mut() {
            root.software_trigger()?;
            let full = root.receive(1_000_000_000)?;
            let w = full.image.width();
            for (i, v) in full.image.data().iter().enumerate() {
                let (x, y) = ((i % w) as i64, (i / w) as i64);
                let inside = x >= i64::from(m.x)
                    && x < i64::from(m.x) + i64::from(m.width)
                    && y >= i64::from(m.y)
                    && y < i64::from(m.y) + i64::from(m.height);
                if !inside && *v != 0.0 {
                    outside += 1;
                }
            }
        }
        let ok = mm.pixels == 0 && outside == 0;
        if !ok {
            failures += 1;
        }
        let mut line = format!(
            "{} {:>3} {:<28} {} px differ",
            if ok { "ok  " } else { "FAIL" },
            k,
            r.name,
            mm.pixels
        );
        if let Some((x, y, got, want)) = mm.first {
            line.push_str(&format!(
                " (first at {x},{y}: grabbed {got}, pattern {want})"
            ));
        }
        if a.expect_black_outside {
            line.push_str(&format!("; {outside} lit px outside the monitor"));
        }
        println!("{line}");
    }
    println!(
        "verified '{}' on {} ({} {}x{} at {},{}) with {} / {} / {}: {} of {} patterns exact",
        set.name,
        m.name,
        m.index,
        m.width,
        m.height,
        m.x,
        m.y,
        window.gpu().backend,
        window.gpu().adapter,
        window.gpu().surface_format,
        rs.len() - failures,
        rs.len()
    );
    anyhow::ensure!(
        failures == 0,
        "{failures} of {} patterns were not shown exactly",
        rs.len()
    );
    Ok(())
}

/// The whole X screen (the root window), as it is now.
#[cfg(all(feature = "window", feature = "screen"))]
fn root_rect() -> anyhow::Result<skinrig::rig::camera::screen::ScreenRect> {
    use x11rb::connection::Connection;
    use x11rb::protocol::xproto::ConnectionExt;
    let (conn, screen) = x11rb::connect(None).context("connecting to the X server")?;
    let root = conn
        .setup()
        .roots
        .get(screen)
        .map(|s| s.root)
        .context("the X server has no such screen")?;
    let g = conn
        .get_geometry(root)
        .context("GetGeometry")?
        .reply()
        .context("GetGeometry")?;
    Ok(skinrig::rig::camera::screen::ScreenRect {
        x: 0,
        y: 0,
        width: u32::from(g.width),
        height: u32::from(g.height),
    })
}

#[cfg(all(feature = "window", not(feature = "screen")))]
fn verify(
    _host: &skinrig::rig::projector::window::WindowHost,
    _settings: &WindowSettings,
    _set: &PatternSet,
    _a: &ProjectArgs,
) -> anyhow::Result<()> {
    Err(skinrig::rig::DeviceError::Unsupported {
        backend: "X11 screen grab (project --verify)".into(),
        feature: "screen".into(),
    }
    .into())
}

#[cfg(not(feature = "window"))]
pub fn project(_a: ProjectArgs) -> anyhow::Result<()> {
    Err(skinrig::rig::DeviceError::Unsupported {
        backend: "window projector".into(),
        feature: "window".into(),
    }
    .into())
}
