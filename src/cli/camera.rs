//! `skinrig cameras` and `skinrig camera test`: what a build can open, and a camera tried on its
//! own with the capture loop's frame matching, before a session depends on it.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use serde::Serialize;
use skinrig::rig::capture::{shoot, FrameFaults, Shot};
use skinrig::rig::clock::ms_to_ns;
use skinrig::rig::{
    self, AcceptedCameraSettings, Camera, CameraBackend, CameraConfig, CameraInfo, CameraSettings,
    Clock, FrameTracker, SystemClock, Trigger, TriggerInfo, TriggerKind, TriggerSettings,
};

#[derive(Debug, Args)]
pub struct CamerasArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct CameraArgs {
    #[command(subcommand)]
    pub command: CameraCommand,
}

#[derive(Debug, Subcommand)]
pub enum CameraCommand {
    /// Open and configure a camera, capture N frames through the capture loop's matching
    /// (frame counter and exposure stamp) and report what came back.
    Test(CameraTestArgs),
}

#[derive(Debug, Args)]
pub struct CameraTestArgs {
    /// `v4l2:/dev/videoN`, `aravis:<device id>`, `nokhwa:<index>` (as `skinrig cameras` lists
    /// them) or `sim`.
    pub camera: String,
    /// Frames to capture.
    #[arg(long, default_value_t = 10)]
    pub frames: u32,
    /// Who fires each exposure: `software`, `free-run` or `serial:PORT` (a trigger box wired
    /// to the camera's `--line`). Default: free-run for V4L2, software otherwise.
    #[arg(long)]
    pub trigger: Option<String>,
    /// The camera input a serial trigger box is wired to.
    #[arg(long, default_value = "Line1")]
    pub line: String,
    #[arg(long, value_name = "US")]
    pub exposure_us: Option<f64>,
    #[arg(long, value_name = "DB")]
    pub gain_db: Option<f64>,
    /// Pixel format: V4L2 fourcc (`GREY`, `Y16`, `YUYV`) or GenICam (`Mono8`, `Mono16`).
    #[arg(long)]
    pub format: Option<String>,
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// Frame rate to ask for, Hz.
    #[arg(long, value_name = "HZ")]
    pub fps: Option<f64>,
    /// Driver buffers.
    #[arg(long)]
    pub buffers: Option<u32>,
    /// A device control to set and read back (V4L2 control name or GenICam feature);
    /// repeat for several.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub set: Vec<String>,
    /// How long to wait for each frame beyond the exposure, ms.
    #[arg(long, default_value_t = 2000.0, value_name = "MS")]
    pub timeout_ms: f64,
    /// Retries of a frame that was dropped or did not match.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
    /// Write every received frame here (16-bit PNG, atomically) as it arrives: a new or empty
    /// folder (one holding files is refused).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the report as JSON (also on failure, with `error`).
    #[arg(long)]
    pub json: bool,
}

/// Frames a test may ask for: enough for any check, bounded so a typo can't fill the disk.
const MAX_TEST_FRAMES: u32 = 100_000;

#[derive(Debug, Serialize)]
struct FrameRow {
    sequence: u64,
    exposure_start_ns: u64,
    trigger_count: Option<u64>,
    attempt: u32,
    mean_dn: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    file: Option<String>,
}

#[derive(Debug, Serialize)]
struct TestReport {
    camera: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    info: Option<CameraInfo>,
    trigger: Option<TriggerInfo>,
    frames_requested: u32,
    frames_received: u32,
    dropped: u32,
    stale: u32,
    duplicates: u32,
    lost: u32,
    retries: u32,
    accepted: Option<AcceptedCameraSettings>,
    /// The camera's stream statistics where it keeps any (GenICam).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    stream: BTreeMap<String, u64>,
    frames: Vec<FrameRow>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

/// `v4l2:/dev/video0` → (V4l2, Some("/dev/video0")).
fn parse_camera(spec: &str) -> anyhow::Result<(CameraBackend, Option<String>)> {
    let (kind, device) = match spec.split_once(':') {
        Some((k, d)) => (k, Some(d.to_string()).filter(|d| !d.is_empty())),
        None => (spec, None),
    };
    let backend = match kind {
        "v4l2" => CameraBackend::V4l2,
        "aravis" => CameraBackend::Aravis,
        "nokhwa" => CameraBackend::Nokhwa,
        "sim" => CameraBackend::Sim,
        other => bail!(
            "camera '{spec}': unknown backend '{other}' (use v4l2:/dev/videoN, aravis:<id>, nokhwa:<index> or sim)"
        ),
    };
    Ok((backend, device))
}

fn parse_trigger(
    spec: Option<&str>,
    backend: CameraBackend,
    line: &str,
) -> anyhow::Result<TriggerSettings> {
    let mut t = TriggerSettings {
        line: line.to_string(),
        ..TriggerSettings::default()
    };
    match spec {
        None if matches!(backend, CameraBackend::V4l2 | CameraBackend::Nokhwa) => {
            t.kind = TriggerKind::FreeRun
        }
        None | Some("software") => t.kind = TriggerKind::Software,
        Some("free-run") => t.kind = TriggerKind::FreeRun,
        Some(s) => match s.strip_prefix("serial:") {
            Some(port) if !port.is_empty() => {
                t.kind = TriggerKind::Serial;
                t.port = Some(port.to_string());
            }
            _ => bail!("--trigger '{s}': use software, free-run or serial:PORT"),
        },
    }
    Ok(t)
}

fn parse_controls(set: &[String]) -> anyhow::Result<BTreeMap<String, i64>> {
    set.iter()
        .map(|kv| {
            let (k, v) = kv
                .split_once('=')
                .with_context(|| format!("--set '{kv}': expected NAME=VALUE"))?;
            let v: i64 = v
                .trim()
                .parse()
                .with_context(|| format!("--set '{kv}': the value must be an integer"))?;
            Ok((k.trim().to_string(), v))
        })
        .collect()
}

/// The devices under test: a real camera on its own, or the simulated rig's.
struct Devices {
    camera: Box<dyn Camera>,
    trigger: Box<dyn Trigger>,
    clock: Arc<dyn Clock>,
}

fn open_devices(a: &CameraTestArgs) -> anyhow::Result<Devices> {
    let (backend, device) = parse_camera(&a.camera)?;
    let trigger_settings = parse_trigger(a.trigger.as_deref(), backend, &a.line)?;
    if backend == CameraBackend::Sim {
        let cfg = skinrig::session::SessionConfig::embedded_default()?;
        let r = rig::camera::sim::open_rig(&cfg.sim, &trigger_settings)
            .context("cannot open the simulated rig")?;
        return Ok(Devices {
            camera: r.camera,
            trigger: r.trigger,
            clock: r.clock,
        });
    }
    let mut cfg = CameraConfig {
        kind: backend,
        device,
        pixel_format: a.format.clone(),
        width: a.width,
        height: a.height,
        frame_rate_hz: a.fps,
        controls: parse_controls(&a.set)?,
        ..CameraConfig::default()
    };
    if let Some(b) = a.buffers {
        cfg.buffers = b;
    }
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let camera = rig::open_camera(&cfg, clock.clone())
        .with_context(|| format!("cannot open camera {}", a.camera))?;
    let trigger = rig::trigger::open(&trigger_settings).context("cannot open the trigger")?;
    Ok(Devices {
        camera,
        trigger,
        clock,
    })
}

fn mean(data: &[f32]) -> f64 {
    if data.is_empty() {
        return f64::NAN;
    }
    data.iter().map(|&v| f64::from(v)).sum::<f64>() / data.len() as f64
}

/// Captures `a.frames` frames into `report`; an error leaves what was received in it.
fn capture(a: &CameraTestArgs, d: &mut Devices, report: &mut TestReport) -> anyhow::Result<()> {
    let mut settings = CameraSettings::default();
    if let Some(e) = a.exposure_us {
        settings.exposure_us = e;
    }
    if let Some(g) = a.gain_db {
        settings.gain_db = g;
    }
    let accepted = d
        .camera
        .configure(&settings)
        .context("cannot configure the camera")?;
    let exposure_us = accepted.exposure_us;
    report.accepted = Some(accepted);
    report.info = Some(d.camera.info());
    // No pattern to wait for: any frame exposed after the test began will do.
    let start_ns = d.clock.now_ns();
    d.camera
        .set_trigger_mode(&d.trigger.camera_mode())
        .context("cannot start the camera in the trigger's mode")?;
    if let Some(out) = &a.out {
        skinrig::io::claim_output_dir(out).context("--out")?;
    }
    let exposure_ns = if exposure_us.is_finite() && exposure_us > 0.0 {
        ms_to_ns(exposure_us / 1e3)
    } else {
        0
    };
    let timeout_ns = ms_to_ns(a.timeout_ms).saturating_add(exposure_ns);
    let mut tracker = FrameTracker::default();
    let mut faults = FrameFaults::default();
    for k in 0..a.frames {
        let mut history = Vec::new();
        let mut got = None;
        for attempt in 0..=a.retries {
            match shoot(
                d.camera.as_mut(),
                d.trigger.as_mut(),
                d.clock.as_ref(),
                &mut tracker,
                start_ns,
                timeout_ns,
                ms_to_ns(5.0),
                &mut faults,
                &mut history,
            )
            .with_context(|| format!("frame {k}"))?
            {
                Shot::Frame { frame, fired, .. } => {
                    got = Some((frame, fired, attempt));
                    break;
                }
                Shot::Missed(why) => {
                    history.push(format!("attempt {attempt}: {why}"));
                    report.retries += u32::from(attempt < a.retries);
                }
            }
        }
        report.dropped = faults.dropped;
        report.stale = faults.stale;
        report.duplicates = faults.duplicate;
        report.lost = faults.lost;
        let Some((frame, fired, attempt)) = got else {
            bail!(
                "frame {k}: no valid frame after {} attempts ({})",
                a.retries + 1,
                history.join("; ")
            );
        };
        let file = match &a.out {
            Some(out) => {
                let path = skinrig::io::write_frame(&out.join(format!("{k:05}")), &frame.image)?;
                Some(path.display().to_string())
            }
            None => None,
        };
        report.frames.push(FrameRow {
            sequence: frame.sequence,
            exposure_start_ns: frame.exposure_start_ns,
            trigger_count: fired.map(|f| f.count),
            attempt,
            mean_dn: mean(frame.image.data()),
            file,
        });
        report.frames_received += 1;
    }
    Ok(())
}

pub fn test(a: CameraTestArgs) -> anyhow::Result<()> {
    if a.frames == 0 || a.frames > MAX_TEST_FRAMES {
        bail!(
            "--frames must be in 1..={MAX_TEST_FRAMES}, got {}",
            a.frames
        );
    }
    if !a.timeout_ms.is_finite() || a.timeout_ms <= 0.0 || a.timeout_ms > 600_000.0 {
        bail!("--timeout-ms must be in (0, 600000], got {}", a.timeout_ms);
    }
    let mut report = TestReport {
        camera: a.camera.clone(),
        info: None,
        trigger: None,
        frames_requested: a.frames,
        frames_received: 0,
        dropped: 0,
        stale: 0,
        duplicates: 0,
        lost: 0,
        retries: 0,
        accepted: None,
        stream: BTreeMap::new(),
        frames: Vec::new(),
        error: None,
    };
    let result = open_devices(&a).and_then(|mut d| {
        report.trigger = Some(d.trigger.info());
        let r = capture(&a, &mut d, &mut report);
        report.stream = d.camera.stream_stats();
        r
    });
    if let Err(e) = &result {
        report.error = Some(super::error_chain(e));
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).context("cannot print the report")?
        );
    } else {
        print_report(&report);
    }
    result.with_context(|| {
        format!(
            "camera test of {} stopped after {} of {} frames",
            a.camera, report.frames_received, a.frames
        )
    })
}

fn print_report(r: &TestReport) {
    println!("camera      {}", r.camera);
    if let Some(i) = &r.info {
        println!(
            "            {} ({}x{}, {} channel(s), {} bit)",
            i.name, i.width, i.height, i.channels, i.bit_depth
        );
    }
    if let Some(t) = &r.trigger {
        println!("trigger     {} ({:?} matching)", t.name, t.matching);
    }
    if let Some(acc) = &r.accepted {
        println!(
            "accepted    exposure {} µs, gain {} dB",
            acc.exposure_us, acc.gain_db
        );
        for s in &acc.settings {
            println!(
                "            {:<28} asked {:<12} got {:<12} {}",
                s.name,
                s.requested.as_deref().unwrap_or("-"),
                s.accepted.as_deref().unwrap_or("-"),
                s.note.as_deref().unwrap_or("")
            );
        }
    }
    println!(
        "frames      {} of {} received ({} retries, {} dropped, {} stale, {} repeated, {} lost in the camera)",
        r.frames_received, r.frames_requested, r.retries, r.dropped, r.stale, r.duplicates, r.lost
    );
    for (k, v) in &r.stream {
        println!("stream      {k} {v}");
    }
    for f in &r.frames {
        println!(
            "  #{:<8} start {:>14} ns  trigger {:>6}  attempt {}  mean {:.2} DN",
            f.sequence,
            f.exposure_start_ns,
            f.trigger_count.map_or("-".to_string(), |c| c.to_string()),
            f.attempt,
            f.mean_dn
        );
    }
}

#[derive(Debug, Serialize)]
struct BackendListing {
    backend: &'static str,
    built: bool,
    /// The cargo feature that builds it.
    feature: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    devices: Option<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

#[cfg_attr(
    not(any(feature = "v4l2", feature = "aravis", feature = "nokhwa")),
    allow(dead_code)
)]
fn listing<T: Serialize>(
    backend: &'static str,
    feature: &'static str,
    r: Result<Vec<T>, rig::DeviceError>,
) -> BackendListing {
    let (devices, error) = match r {
        Ok(list) => (
            Some(serde_json::to_value(list).unwrap_or(serde_json::Value::Null)),
            None,
        ),
        Err(e) => (None, Some(e.to_string())),
    };
    BackendListing {
        backend,
        built: true,
        feature,
        devices,
        error,
    }
}

#[cfg_attr(
    all(feature = "v4l2", feature = "aravis", feature = "nokhwa"),
    allow(dead_code)
)]
fn not_built(backend: &'static str, feature: &'static str) -> BackendListing {
    BackendListing {
        backend,
        built: false,
        feature,
        devices: None,
        error: None,
    }
}

fn list_v4l2() -> BackendListing {
    #[cfg(feature = "v4l2")]
    {
        listing("v4l2", "v4l2", rig::camera::v4l2::list())
    }
    #[cfg(not(feature = "v4l2"))]
    {
        not_built("v4l2", "v4l2")
    }
}

fn list_aravis() -> BackendListing {
    #[cfg(feature = "aravis")]
    {
        listing("aravis", "aravis", rig::camera::aravis::list())
    }
    #[cfg(not(feature = "aravis"))]
    {
        not_built("aravis", "aravis")
    }
}

fn list_nokhwa() -> BackendListing {
    #[cfg(feature = "nokhwa")]
    {
        listing("nokhwa", "nokhwa", rig::camera::nokhwa::list())
    }
    #[cfg(not(feature = "nokhwa"))]
    {
        not_built("nokhwa", "nokhwa")
    }
}

pub fn cameras(a: CamerasArgs) -> anyhow::Result<()> {
    let all = [list_v4l2(), list_aravis(), list_nokhwa()];
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&all).context("cannot print the listing")?
        );
        return Ok(());
    }
    for b in &all {
        if !b.built {
            println!(
                "{:<8} not in this build (cargo feature `{}`, or `hardware` for every backend)",
                b.backend, b.feature
            );
            continue;
        }
        if let Some(e) = &b.error {
            println!("{:<8} cannot list: {e}", b.backend);
            continue;
        }
        let devices = b
            .devices
            .as_ref()
            .and_then(|d| d.as_array())
            .cloned()
            .unwrap_or_default();
        if devices.is_empty() {
            println!("{:<8} no devices found", b.backend);
        }
        for d in devices {
            println!("{:<8} {}", b.backend, summary(&d));
        }
    }
    println!("sim      the simulated camera (`skinrig camera test sim`)");
    Ok(())
}

/// One line for a listed device: its identifying fields, whatever the backend calls them.
fn summary(d: &serde_json::Value) -> String {
    let keys = [
        "path", "id", "name", "driver", "card", "vendor", "model", "serial", "address", "protocol",
    ];
    keys.iter()
        .filter_map(|k| {
            d.get(*k)
                .and_then(|v| v.as_str())
                .filter(|v| !v.is_empty())
                .map(|v| format!("{k}={v}"))
        })
        .collect::<Vec<_>>()
        .join("  ")
}

pub fn run(a: CameraArgs) -> anyhow::Result<()> {
    match a.command {
        CameraCommand::Test(t) => test(t),
    }
}
