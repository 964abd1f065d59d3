use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use skinrig::io;
use skinrig::pattern::{PatternRole, PatternSet};
use skinrig::separate::{
    BlackLevel, EstimatorKind, FrameRole, NoiseModel, SeparationSettings, Separator,
};
use skinrig::session::export::write_separation;
use skinrig::session::plan::pattern_frame_role;

#[derive(Debug, Args)]
pub struct SeparateArgs {
    /// Re-separate a session folder from its manifest (frames and roles as recorded).
    #[arg(long, conflicts_with_all = ["white", "black", "dark", "frames"])]
    pub session: Option<PathBuf>,
    /// Camera dark frame, subtracted from every frame first.
    #[arg(long)]
    pub dark: Option<PathBuf>,
    /// Projector black level b (ratio of unlit to lit emission).
    #[arg(long, conflicts_with_all = ["white", "black"])]
    pub black_level: Option<f64>,
    /// White frame (all lit): b is estimated from it and --black; enables the QA closure map and
    /// the background mask.
    #[arg(long, requires = "black")]
    pub white: Option<PathBuf>,
    /// Black frame (all unlit).
    #[arg(long, requires = "white")]
    pub black: Option<PathBuf>,
    /// Estimator: see docs/separation.md. Default: the session default.
    #[arg(long)]
    pub estimator: Option<String>,
    /// Lit fraction α of the shifted patterns.
    #[arg(long, default_value_t = 0.5)]
    pub lit_fraction: f64,
    /// The pattern set the frames show (shipped name or TOML path): the FRAMEs are its
    /// high-frequency patterns in the set's order (`skinrig patterns show SET`), so the `fit`
    /// estimator knows each checkerboard's offsets. Without it, `fit` falls back to `classify`.
    #[arg(long)]
    pub pattern_set: Option<String>,
    /// Saturation level in DN (pixels reaching it in any frame are masked).
    #[arg(long)]
    pub saturation_dn: Option<f32>,
    /// Camera noise model for the classify estimator: gain in DN per electron
    /// (σ² = gain·DN + read²). Without it σ is estimated from the samples.
    #[arg(long, requires = "read_noise_dn")]
    pub gain_dn_per_electron: Option<f64>,
    /// Camera read noise in DN (with --gain-dn-per-electron).
    #[arg(long, requires = "gain_dn_per_electron")]
    pub read_noise_dn: Option<f64>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The shifted-pattern frames (or, for the sinusoid estimator, the N phases in order).
    pub frames: Vec<PathBuf>,
}

pub fn run(a: SeparateArgs) -> anyhow::Result<()> {
    let estimator = a
        .estimator
        .as_deref()
        .map(str::parse::<EstimatorKind>)
        .transpose()?;
    // Flags override; with --session the rest comes from the recorded settings.
    let apply = |settings: &mut SeparationSettings| {
        if let Some(e) = estimator {
            settings.estimator = e;
        }
        if let Some(b) = a.black_level {
            settings.black_level = BlackLevel::Given(b);
        }
        if a.saturation_dn.is_some() {
            settings.saturation_dn = a.saturation_dn;
        }
        if let (Some(g), Some(r)) = (a.gain_dn_per_electron, a.read_noise_dn) {
            settings.noise = Some(NoiseModel {
                gain_dn_per_electron: g,
                read_noise_dn: r,
            });
        }
    };
    if a.session.is_none() && a.black_level.is_none() && a.white.is_none() {
        bail!("give --black-level B, or --white W --black K to estimate it");
    }

    let sep = if let Some(dir) = &a.session {
        let (sep, _) = skinrig::session::reseparate(dir, apply)
            .with_context(|| format!("cannot re-separate session {}", dir.display()))?;
        sep
    } else {
        let mut settings = SeparationSettings::default();
        apply(&mut settings);
        settings.validate()?;
        if a.frames.is_empty() {
            bail!("no frames given: list the shifted-pattern frames after the options");
        }
        // The first frame is read once: for its shape here, then pushed in the loop below.
        let mut first = Some(io::read_image(&a.frames[0])?);
        let (w, h, c) = first.as_ref().map_or((0, 0, 0), |f| f.shape());
        let mut sep = Separator::new(w, h, c, settings.clone())?;
        if let Some(d) = &a.dark {
            sep.set_dark(&io::read_image(d)?)
                .with_context(|| format!("dark frame {}", d.display()))?;
        }
        if let (Some(wp), Some(kp)) = (&a.white, &a.black) {
            sep.push(
                &io::read_image(wp)?,
                FrameRole::White,
                &wp.display().to_string(),
            )?;
            sep.push(
                &io::read_image(kp)?,
                FrameRole::Black,
                &kp.display().to_string(),
            )?;
        }
        let n = a.frames.len();
        let set_roles = match &a.pattern_set {
            Some(name) => {
                let set = PatternSet::resolve(name)?;
                let roles: Vec<FrameRole> = set
                    .patterns
                    .iter()
                    .filter(|p| p.role() == PatternRole::HighFrequency)
                    .filter_map(pattern_frame_role)
                    .collect();
                if roles.len() != n {
                    bail!(
                        "--pattern-set {name} has {} high-frequency patterns, but {n} frames were \
                         given; pass them in the set's order (`skinrig patterns show {name}`)",
                        roles.len()
                    );
                }
                Some(roles)
            }
            None => None,
        };
        for (k, path) in a.frames.iter().enumerate() {
            let image = match first.take() {
                Some(f) => f,
                None => io::read_image(path)?,
            };
            let role = if settings.estimator.needs_sinusoids() {
                FrameRole::Sinusoid {
                    phase_rad: std::f64::consts::TAU * k as f64 / n as f64,
                    phases: n,
                }
            } else if let Some(role) = set_roles.as_ref().and_then(|r| r.get(k)) {
                *role
            } else {
                FrameRole::HighFrequency {
                    lit_fraction: a.lit_fraction,
                }
            };
            sep.push_owned(image, role, &path.display().to_string())?;
        }
        sep.finish()?
    };
    // Created only now: a failed separation leaves no empty output folder behind.
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let files = write_separation(&a.out, &sep, io::ExrCompression::default(), true)?;
    println!(
        "separated with {} (b = {:.4}); wrote {} in {}",
        sep.estimator,
        sep.black_level,
        files.join(" "),
        a.out.display()
    );
    Ok(())
}
