//! `skinrig bench`: run time against error, and throughput against the machine's bandwidth.
//! Tables are printed side by side in one run, so ratios (not absolute times) carry the claims.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use rayon::prelude::*;
use skinrig::image::Image;
use skinrig::separate::{BlackLevel, EstimatorKind, FrameRole, SeparationSettings, Separator};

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

fn separate_stream(size: usize, frames: &[Image]) -> anyhow::Result<skinrig::separate::Separation> {
    let settings = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.02),
        ..SeparationSettings::default()
    };
    let mut sep = Separator::new(size, size, 3, settings)?;
    for f in frames {
        sep.push(
            f,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            "synthetic",
        )?;
    }
    Ok(sep.finish()?)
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

    let mut sink = 0f64;
    let read_s = best_of(a.reps, || {
        for f in &frames {
            sink += f.data().par_chunks(1 << 16).map(read_pass).sum::<f64>();
        }
        Ok(())
    })?;
    let sep_s = best_of(a.reps, || {
        let s = separate_stream(a.size, &frames)?;
        sink += f64::from(s.direct.data()[0]);
        Ok(())
    })?;
    // The fold alone, state allocated (and first touched) outside the timing.
    let n = a.size * a.size * 3;
    let mut mx = vec![f32::NEG_INFINITY; n];
    let mut mn = vec![f32::INFINITY; n];
    let kernel_s = best_of(a.reps, || {
        for batch in frames.chunks(skinrig::separate::DEFAULT_BATCH_FRAMES) {
            let slices: Vec<&[f32]> = batch.iter().map(|f| f.data()).collect();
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
    println!("separation_s {sep_s:.4}");
    println!("separation_gb_s {:.2}", gbs(sep_s));
    println!("separation_to_bandwidth {:.2}", read_s / sep_s);
    println!("fold_batch_s {kernel_s:.4}");
    println!("fold_batch_to_bandwidth {:.2}", read_s / kernel_s);
    println!(
        "# separation_* = Separator max-min end to end (new, {} frames in batches of {}, finish: \
         state and outputs allocated inside); fold_batch_* = the batched fold alone",
        a.frames,
        skinrig::separate::DEFAULT_BATCH_FRAMES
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
    let settings = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.02),
        ..SeparationSettings::default()
    };
    let mut sep = Separator::new(side, side, 3, settings)?;
    for k in 0..n {
        let im = Image::from_vec(side, side, 3, synthetic_frame(side, k))?;
        sep.push(
            &im,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            "synthetic",
        )?;
    }
    Ok(sep.finish()?.direct)
}
