//! `skinrig bench separation`: run time against error on the simulated rig.
//!
//! For every shift count and noise level the simulated rig captures one set of frames (dark,
//! white, black, the shifted checkerboards or sinusoid phases); every estimator then separates
//! the same frames, so rows differ by estimator only. Error is relative RMSE against the
//! simulator's ground truth over foreground, unsaturated pixels.

use std::time::Instant;

use anyhow::Context;
use clap::Args;
use skinrig::image::Image;
use skinrig::pattern::{PatternRole, PatternSet};
use skinrig::separate::{EstimatorKind, FrameRole, NoiseModel, SeparationSettings, Separator};
use skinrig::session::manifest::TruthError;
use skinrig::session::plan::pattern_frame_role;
use skinrig::session::truth::truth_error_of;
use skinrig::sim::{SimConfig, SimRig};

#[derive(Debug, Args)]
pub struct SeparationBenchArgs {
    /// Fewer cases (one noise level, two shift counts) for a quick look.
    #[arg(long)]
    pub quick: bool,
    /// Print the table as Markdown (for docs/).
    #[arg(long)]
    pub markdown: bool,
    /// Simulator seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Noise levels to run (relative RMS noise of a white frame, comma-separated; 0 is a
    /// noise-free camera). Default: 0.005,0.01,0.02,0.04 (--quick: 0.01).
    #[arg(long, value_delimiter = ',')]
    pub noise: Vec<f64>,
    /// Shift counts per axis of the checkerboard grid (comma-separated). Default: 3,4,5,6
    /// (--quick: 3,5).
    #[arg(long, value_delimiter = ',')]
    pub shifts: Vec<usize>,
}

struct Frames {
    dark: Image,
    white: Image,
    black: Image,
    hf: Vec<(Image, FrameRole)>,
}

fn checker_set(shifts: usize) -> anyhow::Result<PatternSet> {
    let text = format!(
        "name = \"bench-checker-{shifts}x{shifts}\"\n\
         description = \"bench: {shifts}x{shifts} shifts of an 8 px checkerboard\"\n\
         [[group]]\nkind = \"checker\"\nsquare_px = 8\nshifts = [{shifts}, {shifts}]\n\
         [[group]]\nkind = \"white\"\n[[group]]\nkind = \"black\"\n"
    );
    Ok(PatternSet::from_toml_str(&text, "bench")?)
}

fn capture(rig: &SimRig, set: &PatternSet) -> anyhow::Result<Frames> {
    let (w, h) = rig.projector_size();
    let exposure = rig.config().camera.exposure_us;
    let mut index = 0u64;
    let mut next = |drive: Option<&[u8]>| -> anyhow::Result<Image> {
        index += 1;
        Ok(match drive {
            Some(d) => rig.capture(d, exposure, index)?,
            None => rig.capture_dark(exposure, index)?,
        })
    };
    let dark = next(None)?;
    let (mut white, mut black, mut hf) = (None, None, Vec::new());
    for p in &set.patterns {
        let frame = next(Some(&p.render_u8(w, h, &set.gamma)))?;
        match p.role() {
            PatternRole::White => white = Some(frame),
            PatternRole::Black => black = Some(frame),
            PatternRole::HighFrequency => {
                let role = pattern_frame_role(p).context("a high-frequency pattern has no role")?;
                hf.push((frame, role));
            }
            PatternRole::Sinusoid {
                phases, phase_rad, ..
            } => hf.push((frame, FrameRole::Sinusoid { phase_rad, phases })),
            PatternRole::Line => {}
        }
    }
    Ok(Frames {
        dark,
        white: white.context("bench set has no white frame")?,
        black: black.context("bench set has no black frame")?,
        hf,
    })
}

struct Row {
    estimator: EstimatorKind,
    n: usize,
    noise: f64,
    ms: f64,
    direct: f64,
    global: f64,
    direct_bias: f64,
}

impl Row {
    fn new(estimator: EstimatorKind, n: usize, noise: f64, ms: f64, e: &TruthError) -> Self {
        Self {
            estimator,
            n,
            noise,
            ms,
            direct: e.direct_rel_rmse,
            global: e.global_rel_rmse,
            direct_bias: e.direct_rel_bias,
        }
    }
}

fn separate(
    rig: &SimRig,
    frames: &Frames,
    estimator: EstimatorKind,
) -> anyhow::Result<(f64, TruthError)> {
    let cam = &rig.config().camera;
    let settings = SeparationSettings {
        estimator,
        noise: Some(NoiseModel {
            gain_dn_per_electron: cam.gain_dn_per_e,
            read_noise_dn: cam.read_noise_e * cam.gain_dn_per_e,
        }),
        ..SeparationSettings::default()
    };
    let (w, h, c) = frames.white.shape();
    let t = Instant::now();
    let mut sep = Separator::new(w, h, c, settings)?;
    sep.set_dark(&frames.dark)?;
    sep.push(&frames.white, FrameRole::White, "white")?;
    sep.push(&frames.black, FrameRole::Black, "black")?;
    for (k, (f, role)) in frames.hf.iter().enumerate() {
        sep.push(f, *role, &format!("frame {k}"))?;
    }
    let out = sep.finish()?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let gt = rig.ground_truth();
    let err = truth_error_of(&out, &gt.direct, &gt.global, &gt.background, None)
        .context("no foreground pixels to compare")?;
    Ok((ms, err))
}

pub fn run(a: SeparationBenchArgs) -> anyhow::Result<()> {
    let noises: &[f64] = match (a.noise.is_empty(), a.quick) {
        (false, _) => &a.noise,
        (true, true) => &[0.01],
        (true, false) => &[0.005, 0.01, 0.02, 0.04],
    };
    let shifts: &[usize] = match (a.shifts.is_empty(), a.quick) {
        (false, _) => &a.shifts,
        (true, true) => &[3, 5],
        (true, false) => &[3, 4, 5, 6],
    };
    if let Some(bad) = noises
        .iter()
        .find(|n| !n.is_finite() || **n < 0.0 || **n >= 1.0)
    {
        anyhow::bail!("--noise {bad}: a noise level must be in [0, 1)");
    }
    if let Some(bad) = shifts.iter().find(|s| **s < 1 || **s > 16) {
        anyhow::bail!("--shifts {bad}: shifts per axis must be in 1..=16");
    }
    let base_cfg = SimConfig {
        seed: a.seed,
        ..SimConfig::default()
    };
    let base = SimRig::new(&base_cfg)?;
    let white_dn = base.white_level_dn();
    let mut rows = Vec::new();
    for &noise in noises {
        let mut cfg = base_cfg.clone();
        if noise > 0.0 {
            cfg.camera = cfg.camera.with_relative_noise(noise, white_dn)?;
        } else {
            cfg.camera.noise_free = true;
        }
        let rig = SimRig::new(&cfg)?;
        for &s in shifts {
            let set = checker_set(s)?;
            let frames = capture(&rig, &set)?;
            for est in [
                EstimatorKind::MaxMin,
                EstimatorKind::Classify,
                EstimatorKind::Fit,
            ] {
                let (ms, e) = separate(&rig, &frames, est)?;
                rows.push(Row::new(est, frames.hf.len(), noise, ms, &e));
            }
        }
        for name in ["sinusoid-3", "sinusoid-8"] {
            let set = PatternSet::shipped(name)?;
            let frames = capture(&rig, &set)?;
            let (ms, e) = separate(&rig, &frames, EstimatorKind::Sinusoid)?;
            rows.push(Row::new(
                EstimatorKind::Sinusoid,
                frames.hf.len(),
                noise,
                ms,
                &e,
            ));
        }
    }
    let (cw, chh, cc) = base.camera_shape();
    println!("# skinrig bench separation: simulated rig {cw}x{chh}x{cc}, seed {}, default scene; error = relative RMSE vs ground truth over foreground", a.seed);
    if a.markdown {
        println!("| estimator | N | noise | time ms | direct RMSE | global RMSE | direct bias |");
        println!("|---|---:|---:|---:|---:|---:|---:|");
    } else {
        println!(
            "{:<10} {:>3} {:>6} {:>9} {:>12} {:>12} {:>12}",
            "estimator", "N", "noise", "time_ms", "direct_rmse", "global_rmse", "direct_bias"
        );
    }
    for r in &rows {
        if a.markdown {
            println!(
                "| {} | {} | {:.1}% | {:.1} | {:.3}% | {:.3}% | {:+.3}% |",
                r.estimator,
                r.n,
                100.0 * r.noise,
                r.ms,
                100.0 * r.direct,
                100.0 * r.global,
                100.0 * r.direct_bias
            );
        } else {
            println!(
                "{:<10} {:>3} {:>5.1}% {:>9.1} {:>11.3}% {:>11.3}% {:>+11.3}%",
                r.estimator.name(),
                r.n,
                100.0 * r.noise,
                r.ms,
                100.0 * r.direct,
                100.0 * r.global,
                100.0 * r.direct_bias
            );
        }
    }
    // The targets, stated where they can be read off.
    for &noise in noises {
        for &s in shifts {
            let n = s * s;
            let find = |e: EstimatorKind| {
                rows.iter()
                    .find(|r| r.estimator == e && r.n == n && r.noise == noise)
            };
            let default = SeparationSettings::default().estimator;
            if let (Some(mm), Some(cl)) = (find(EstimatorKind::MaxMin), find(default)) {
                if n == 25 && noise == 0.01 {
                    println!(
                        "target N=25 noise=1%: {default} (the default) direct {:.3}% global {:.3}% (≤ 1%: {}); error ratio max-min/{default} direct {:.2}x global {:.2}x (≥ 2: {})",
                        100.0 * cl.direct, 100.0 * cl.global,
                        cl.direct <= 0.01 && cl.global <= 0.01,
                        mm.direct / cl.direct, mm.global / cl.global,
                        mm.direct / cl.direct >= 2.0 && mm.global / cl.global >= 2.0
                    );
                }
            }
        }
    }
    Ok(())
}
