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
// `--black-level -0.1` must reach the settings check (which says what is wrong with it), not
// be read by clap as an unknown flag `-0`.
#[command(allow_negative_numbers = true)]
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
    /// How 8-bit frames encode light: `linear` (camera counts) or `srgb` (a display
    /// pipeline's output). Required when any frame is 8-bit: a wrong guess bends the
    /// separation silently.
    #[arg(long, value_parser = ["linear", "srgb"])]
    pub transfer8: Option<String>,
    /// Output folder: a new or empty one (one holding files is refused; with --session, the
    /// session folder too, whose measurement and fit derive from its own separation).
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
    if let Some(dir) = a.session.as_ref().filter(|d| io::same_dir(d, &a.out)) {
        bail!(
            "--out {} is the session folder: its r_direct.exr, r_indirect.exr, region \
             totals, fit.json and maps.exr derive from the separation it holds, and replacing \
             that in place would leave them stale; write the re-separation to a new folder \
             (e.g. --out {}-reseparated)",
            a.out.display(),
            dir.display()
        );
    }
    // Checked before the separation (which may take a while) and again when the folder is
    // taken.
    io::check_output_dir(&a.out).context("--out")?;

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
        let mut reader = FrameReader::new(a.transfer8.as_deref());
        // The first frame is read once: for its shape here, then pushed in the loop below.
        let mut first = Some(reader.read(&a.frames[0])?);
        let (w, h, c) = first.as_ref().map_or((0, 0, 0), |f| f.shape());
        let mut sep = Separator::new(w, h, c, settings.clone())?;
        if let Some(d) = &a.dark {
            sep.set_dark(&reader.read(d)?)
                .with_context(|| format!("dark frame {}", d.display()))?;
        }
        if let (Some(wp), Some(kp)) = (&a.white, &a.black) {
            sep.push(
                &reader.read(wp)?,
                FrameRole::White,
                &wp.display().to_string(),
            )
            .map_err(|e| reader.explain(e))?;
            sep.push(
                &reader.read(kp)?,
                FrameRole::Black,
                &kp.display().to_string(),
            )
            .map_err(|e| reader.explain(e))?;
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
                None => reader.read(path)?,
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
            sep.push_owned(image, role, &path.display().to_string())
                .map_err(|e| reader.explain(e))?;
        }
        sep.finish()?
    };
    // Created only now: a failed separation leaves no empty output folder behind.
    io::claim_output_dir(&a.out).context("--out")?;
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

/// Reads the frames of one separation, all of one kind of sample: float radiance, 16-bit
/// counts and 8-bit codes are on different scales, and a mix separates to nonsense.
struct FrameReader {
    transfer8: Option<io::Transfer8>,
    first: Option<(PathBuf, io::SampleKind, (usize, usize, usize))>,
}

impl FrameReader {
    fn new(transfer8: Option<&str>) -> Self {
        let transfer8 = transfer8.map(|t| match t {
            "srgb" => io::Transfer8::Srgb,
            _ => io::Transfer8::Linear,
        });
        Self {
            transfer8,
            first: None,
        }
    }

    fn read(&mut self, path: &std::path::Path) -> anyhow::Result<skinrig::image::Image> {
        let (image, kind) = io::read_image_kind(path, self.transfer8.unwrap_or_default())?;
        if kind == (io::SampleKind::Integer { bits: 8 }) && self.transfer8.is_none() {
            bail!(
                "{} is an 8-bit image: say how it encodes light with --transfer8 linear \
                 (camera counts) or --transfer8 srgb (a display pipeline's output)",
                path.display()
            );
        }
        match &self.first {
            None => self.first = Some((path.to_path_buf(), kind, image.shape())),
            Some((first, first_kind, _)) if *first_kind != kind => bail!(
                "{} holds {kind}, but {} holds {first_kind}: the frames of one separation \
                 must all be of one kind (convert them, or capture them alike)",
                path.display(),
                first.display()
            ),
            Some(_) => {}
        }
        Ok(image)
    }

    /// A shape mismatch names the frame the shape came from, so the odd file is clear
    /// whichever of the two it is.
    fn explain(&self, e: skinrig::separate::SeparateError) -> anyhow::Error {
        match (&e, &self.first) {
            (
                skinrig::separate::SeparateError::ShapeMismatch { .. },
                Some((first, _, (w, h, c))),
            ) => anyhow::Error::new(e).context(format!(
                "the frames differ in shape: the first, {}, is {w}x{h}x{c}",
                first.display()
            )),
            _ => e.into(),
        }
    }
}
