//! `skinrig bench`: run time against error, and throughput against the machine's bandwidth.
//! Tables are printed side by side in one run, so ratios (not absolute times) carry the claims.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use rayon::prelude::*;
use skinrig::image::Image;
use skinrig::separate::{
    BlackLevel, EstimatorKind, FrameRole, Separation, SeparationSettings, Separator,
    DEFAULT_BATCH_FRAMES,
};

use super::alloc;

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: BenchCommand,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Estimator × shifts × noise on the simulated rig: time, direct/global error, max/min bias.
    Separation(super::bench_sep::SeparationBenchArgs),
    /// Streaming max/min throughput against single-pass read bandwidth, and peak memory vs N.
    Throughput(ThroughputArgs),
    /// Model cost per sample/total, inverse tables, Monte Carlo photons/s per core.
    Models(super::bench_models::BenchModelsArgs),
    /// Two-layer fit recovery: seed and refined bias/spread and time by far region and sample
    /// count on noisy forward-model profiles; --mc adds Monte Carlo profiles.
    Fit(super::bench_fit::BenchFitArgs),
    /// The line-profile evaluator by sample count: weight table against spectral sum (time,
    /// heap, agreement), and the whole fit's time and peak heap up to 10⁵ samples.
    Line(super::bench_line::BenchLineArgs),
    /// The fit on the simulated rig as a session measures it: bias and spread over noise
    /// seeds, dynamic range and time, by HDR bracket.
    Session(super::bench_session::BenchSessionArgs),
    /// Per-pixel maps: Mpixel/s, table build time, max error of every plane vs root finding.
    Maps(super::bench_maps::BenchMapsArgs),
    /// The projector window: show→presented time and switches per second per graphics
    /// backend, and the upload counters proving a switch uploads nothing.
    Window(super::bench_window::BenchWindowArgs),
    /// The daemon's overhead: the same session by the CLI's call and through the API.
    Daemon(super::bench_daemon::BenchDaemonArgs),
    /// The built-in transport table against direct Monte Carlo runs, and the fit's recovery
    /// on Monte Carlo profiles by stage: seed, diffusion refinement, transport.
    Transport(super::bench_transport::BenchTransportArgs),
}

#[derive(Debug, Args)]
pub struct ThroughputArgs {
    /// Frame side in pixels (RGB f32 frames of size × size).
    #[arg(long, default_value_t = 2048)]
    pub size: usize,
    /// Number of frames.
    #[arg(long, default_value_t = 25)]
    pub frames: usize,
    /// Also write the frames as raw little-endian f32 (frame-major) for scripts/bench-numpy.
    #[arg(long)]
    pub write_raw: Option<PathBuf>,
    /// Repetitions (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    match a.command {
        BenchCommand::Separation(s) => super::bench_sep::run(s),
        BenchCommand::Throughput(t) => throughput(t),
        BenchCommand::Models(m) => super::bench_models::run(m),
        BenchCommand::Fit(f) => super::bench_fit::run(f),
        BenchCommand::Line(l) => super::bench_line::run(l),
        BenchCommand::Maps(m) => super::bench_maps::run(m),
        BenchCommand::Session(s) => super::bench_session::run(s),
        BenchCommand::Window(w) => super::bench_window::run(w),
        BenchCommand::Daemon(d) => super::bench_daemon::run(d),
        BenchCommand::Transport(t) => super::bench_transport::run(t),
    }
}

/// Deterministic pseudo-random camera-like frame (12-bit DN values), cheap to make.
fn synthetic_frame(size: usize, k: usize) -> Vec<f32> {
    let n = size * size * 3;
    let mut v = vec![0f32; n];
    v.par_chunks_mut(1 << 16)
        .enumerate()
        .for_each(|(ci, chunk)| {
            let mut s = (k as u64) << 40 ^ (ci as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            for x in chunk.iter_mut() {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                *x = (s >> 52) as f32;
            }
        });
    v
}

/// One read of every sample, as fast as the core can consume them: 16 independent f32 lanes
/// (vectorised), so the pass is bound by memory, not by a serial add chain.
fn read_pass(chunk: &[f32]) -> f64 {
    let mut acc = [0f32; 16];
    let mut it = chunk.chunks_exact(16);
    for c in &mut it {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    let tail: f32 = it.remainder().iter().sum();
    f64::from(acc.iter().sum::<f32>() + tail)
}

fn best_of<F: FnMut() -> anyhow::Result<()>>(reps: usize, mut f: F) -> anyhow::Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

const HF: FrameRole = FrameRole::HighFrequency { lit_fraction: 0.5 };

fn stream_settings() -> SeparationSettings {
    SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.02),
        ..SeparationSettings::default()
    }
}

/// Pushes `frames` in groups of `batch`, as `push_owned` buffers a camera stream (memory stays
/// `batch` frames whatever N is).
fn push_stream(sep: &mut Separator, frames: &[Image], batch: usize) -> anyhow::Result<()> {
    for group in frames.chunks(batch.max(1)) {
        let group: Vec<(&Image, FrameRole, &str)> =
            group.iter().map(|f| (f, HF, "synthetic")).collect();
        sep.push_batch(&group)?;
    }
    Ok(())
}

/// A separation that was computed, so the optimiser cannot drop the work.
fn touch(s: &Separation) -> f64 {
    f64::from(s.direct.data().first().copied().unwrap_or(0.0))
}

fn throughput(a: ThroughputArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.size >= 16 && a.frames >= 2,
        "need --size ≥ 16 and --frames ≥ 2"
    );
    let threads = rayon::current_num_threads();
    tracing::info!(
        frames = a.frames,
        size = a.size,
        "generating synthetic RGB f32 frames"
    );
    let frames = (0..a.frames)
        .map(|k| Image::from_vec(a.size, a.size, 3, synthetic_frame(a.size, k)))
        .collect::<Result<Vec<_>, _>>()?;
    let bytes = (a.frames * a.size * a.size * 3 * 4) as f64;
    let batch = DEFAULT_BATCH_FRAMES;

    let mut sink = 0f64;
    let read_s = best_of(a.reps, || {
        for f in &frames {
            sink += f.data().par_chunks(1 << 16).map(read_pass).sum::<f64>();
        }
        Ok(())
    })?;
    // Cold: a fresh separator per run, so the state and the outputs are fresh allocations whose
    // pages are faulted in (and freed) inside the timing, as for a one-shot CLI run.
    let cold_s = best_of(a.reps, || {
        let mut sep = Separator::new(a.size, a.size, 3, stream_settings())?;
        push_stream(&mut sep, &frames, batch)?;
        sink += touch(&sep.finish()?);
        Ok(())
    })?;
    // Steady state: one long-lived separator, outputs handed back after each run, as a daemon
    // running session after session would; one untimed run first fills its buffer pool.
    let mut sep = Separator::new(a.size, a.size, 3, stream_settings())?;
    let mut finish_s = f64::INFINITY;
    let mut warm_run = |sep: &mut Separator, batch: usize| -> anyhow::Result<()> {
        push_stream(sep, &frames, batch)?;
        let t = Instant::now();
        let s = sep.finish_and_reset()?;
        finish_s = finish_s.min(t.elapsed().as_secs_f64());
        sink += touch(&s);
        sep.recycle(s);
        Ok(())
    };
    warm_run(&mut sep, batch)?;
    let warm_s = best_of(a.reps, || warm_run(&mut sep, batch))?;
    // The same with all frames in one batch: a caller that holds them all (as the NumPy code
    // does) moves the state once instead of once per batch.
    let whole_s = best_of(a.reps, || warm_run(&mut sep, frames.len()))?;
    drop(sep);
    // The fold alone, state allocated (and first touched) outside the timing.
    let n = a.size * a.size * 3;
    let mut mx = vec![f32::NEG_INFINITY; n];
    let mut mn = vec![f32::INFINITY; n];
    let kernel_s = best_of(a.reps, || {
        for group in frames.chunks(batch) {
            let slices: Vec<&[f32]> = group.iter().map(|f| f.data()).collect();
            skinrig::separate::fold_max_min_batch(&mut mx, &mut mn, &slices);
        }
        sink += f64::from(mx[0] + mn[0]);
        Ok(())
    })?;
    let gbs = |s: f64| bytes / s / 1e9;
    println!(
        "# skinrig bench throughput: {} frames of {}x{} RGB f32 ({:.2} GB), {threads} threads, best of {}",
        a.frames, a.size, a.size, bytes / 1e9, a.reps
    );
    println!("read_bandwidth_gb_s {:.2}", gbs(read_s));
    println!("read_s {read_s:.4}");
    for (name, t) in [
        ("cold", cold_s),
        ("warm", warm_s),
        ("warm_one_batch", whole_s),
    ] {
        println!("separation_{name}_s {t:.4}");
        println!("separation_{name}_gb_s {:.2}", gbs(t));
        println!("separation_{name}_to_bandwidth {:.2}", read_s / t);
    }
    println!("finish_warm_s {finish_s:.4}");
    println!("fold_batch_s {kernel_s:.4}");
    println!("fold_batch_to_bandwidth {:.2}", read_s / kernel_s);
    println!(
        "# separation_* = Separator max-min end to end ({} frames pushed in batches of {batch}, \
         finish): cold = a new separator per run (state and outputs freshly allocated and \
         page-faulted inside the timing); warm = one separator reused via finish_and_reset + \
         recycle (no frame-sized allocation); warm_one_batch = warm with all {} frames in one \
         push_batch; finish_warm_s = the best finish_and_reset within the warm runs; fold_batch_* = \
         the batched fold alone (batches of {batch}, state allocated outside the timing)",
        a.frames, a.frames
    );
    std::hint::black_box(sink);

    // Peak heap of streaming separation, frames made one at a time and dropped after the fold.
    let side = (a.size / 2).max(16);
    println!("# peak heap of streaming max/min at {side}x{side} RGB (frames made and dropped one by one)");
    println!("frames peak_heap_mb state_mb_expected");
    for n in [9usize, 25, 49] {
        drop(frames_peak(side, n)?);
        let base = alloc::reset_peak();
        frames_peak(side, n)?;
        let peak = alloc::peak().saturating_sub(base);
        println!(
            "{n} {:.1} {:.1}",
            peak as f64 / 1e6,
            (side * side * 3 * 4 * 2) as f64 / 1e6
        );
    }

    if let Some(path) = &a.write_raw {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?,
        );
        for fr in &frames {
            for x in fr.data() {
                f.write_all(&x.to_le_bytes())?;
            }
        }
        f.flush()?;
    }
    Ok(())
}

fn frames_peak(side: usize, n: usize) -> anyhow::Result<Image> {
    let mut sep = Separator::new(side, side, 3, stream_settings())?;
    for k in 0..n {
        let im = Image::from_vec(side, side, 3, synthetic_frame(side, k))?;
        sep.push(&im, HF, "synthetic")?;
    }
    Ok(sep.finish()?.direct)
}
