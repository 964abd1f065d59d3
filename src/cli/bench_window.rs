//! `skinrig bench window`: time from "show pattern k" to "presented", and pattern switches per
//! second, per graphics backend, in one run; and the proof that a switch uploads nothing (the
//! renderer's upload counters before and after the switches).

// Without the window the commands only return "unsupported"; their imports and helpers idle.
#![cfg_attr(not(feature = "window"), allow(unused_imports, dead_code))]

use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use skinrig::pattern::PatternSet;
use skinrig::rig::projector::window::{run_host, GpuBackend, MonitorSelector, WindowSettings};
use skinrig::rig::{Projector, SystemClock};

#[derive(Debug, Args)]
pub struct BenchWindowArgs {
    /// Monitor index or name.
    #[arg(long, default_value = "0")]
    pub monitor: MonitorSelector,
    /// Backends to run one after the other: auto, vulkan, gl (comma-separated).
    #[arg(long, default_value = "vulkan,gl")]
    pub backends: String,
    /// Timed switches per backend (after 10 untimed).
    #[arg(long, default_value_t = 300)]
    pub switches: usize,
    /// Pattern set cycled through.
    #[arg(long, default_value = "nayar-checker")]
    pub set: String,
    /// Pacing on displays without a refresh rate (Xvfb). High by default so the table shows
    /// the display path's own speed, not the pacing.
    #[arg(long, default_value_t = 10_000.0)]
    pub pace_hz: f64,
}

struct Row {
    backend: String,
    adapter: String,
    format: String,
    size: (u32, u32),
    switches_per_s: f64,
    present_ms: [f64; 3],
    call_ms: [f64; 3],
    uploads_during: u64,
    bytes_during: u64,
    uploads_at_start: u64,
}

fn quantiles(mut v: Vec<f64>) -> [f64; 3] {
    v.sort_by(f64::total_cmp);
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    if v.is_empty() {
        [f64::NAN; 3]
    } else {
        [q(0.5), q(0.95), q(1.0)]
    }
}

fn parse_backend(s: &str) -> anyhow::Result<GpuBackend> {
    Ok(match s.trim() {
        "auto" => GpuBackend::Auto,
        "vulkan" => GpuBackend::Vulkan,
        "gl" => GpuBackend::Gl,
        other => anyhow::bail!("--backends: unknown backend '{other}' (auto, vulkan, gl)"),
    })
}

#[cfg(feature = "window")]
pub fn run(a: BenchWindowArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.switches > 0, "--switches must be at least 1");
    let backends: Vec<GpuBackend> = a
        .backends
        .split(',')
        .map(parse_backend)
        .collect::<anyhow::Result<_>>()?;
    let set = PatternSet::resolve(&a.set)?;
    anyhow::ensure!(
        !set.patterns.is_empty(),
        "pattern set '{}' is empty",
        set.name
    );
    let rows = run_host(move |host| -> anyhow::Result<Vec<Row>> {
        let mut rows = Vec::new();
        for backend in backends {
            let settings = WindowSettings {
                monitor: a.monitor.clone(),
                backend,
                pace_hz: a.pace_hz,
                ..WindowSettings::default()
            };
            let mut w = host
                .open_projector(&settings, Arc::new(SystemClock::new()), None)
                .with_context(|| format!("opening a {backend:?} window"))?;
            let info = w.info();
            w.upload(&skinrig::rig::projector::rasterise(
                &set,
                info.width,
                info.height,
            ))?;
            let n = set.patterns.len();
            for k in 0..10 {
                w.show(k % n)?;
            }
            let before = w.stats()?;
            let mut present = Vec::with_capacity(a.switches);
            let mut call = Vec::with_capacity(a.switches);
            let t0 = Instant::now();
            for k in 0..a.switches {
                let c = Instant::now();
                let p = w.show(k % n)?;
                call.push(c.elapsed().as_secs_f64() * 1e3);
                present.push(p.presented_ns.saturating_sub(p.submitted_ns) as f64 / 1e6);
            }
            let wall = t0.elapsed().as_secs_f64();
            let after = w.stats()?;
            rows.push(Row {
                backend: w.gpu().backend.clone(),
                adapter: w.gpu().adapter.clone(),
                format: w.gpu().surface_format.clone(),
                size: (info.width, info.height),
                switches_per_s: a.switches as f64 / wall,
                present_ms: quantiles(present),
                call_ms: quantiles(call),
                uploads_during: after.texture_uploads - before.texture_uploads,
                bytes_during: after.uploaded_bytes - before.uploaded_bytes,
                uploads_at_start: before.texture_uploads,
            });
            w.close()?;
        }
        Ok(rows)
    })
    .context("projector window")??;
    println!(
        "| backend | adapter | surface | size | switches/s | show→presented ms (median / p95 / max) | call ms (median / p95 / max) | uploads at start | uploads during switches |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {}×{} | {:.1} | {:.2} / {:.2} / {:.2} | {:.2} / {:.2} / {:.2} | {} | {} ({} bytes) |",
            r.backend,
            r.adapter,
            r.format,
            r.size.0,
            r.size.1,
            r.switches_per_s,
            r.present_ms[0],
            r.present_ms[1],
            r.present_ms[2],
            r.call_ms[0],
            r.call_ms[1],
            r.call_ms[2],
            r.uploads_at_start,
            r.uploads_during,
            r.bytes_during
        );
    }
    Ok(())
}

#[cfg(not(feature = "window"))]
pub fn run(_a: BenchWindowArgs) -> anyhow::Result<()> {
    Err(skinrig::rig::DeviceError::Unsupported {
        backend: "window projector".into(),
        feature: "window".into(),
    }
    .into())
}
