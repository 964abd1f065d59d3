//! `skinrig fit --profile FILE …`: the seed procedure and the joint two-layer refinement on one
//! measured profile; prints fit.json to stdout and writes fit.json and fit.svg into --out.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use skinrig::fit::refine::{refine_with, RefineInputs};
use skinrig::fit::report::{svg_with, FitReport};
use skinrig::fit::seed::{seed, FarRegion, SeedSettings, Totals};
use skinrig::fit::transport::{refine_transport, TransportInputs};
use skinrig::fit::{Geometry, Profile};
use skinrig::model::{PatternKind, SampledGeometry, SeparationResponse};

use super::model::{emit, BoundaryArg};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GeometryArg {
    /// A projected line: `x_mm,L[,stderr]`.
    Line,
    /// A pencil beam: `r_mm,R_per_mm2[,stderr]`.
    Point,
}

impl From<GeometryArg> for Geometry {
    fn from(g: GeometryArg) -> Self {
        match g {
            GeometryArg::Line => Geometry::Line,
            GeometryArg::Point => Geometry::Point,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PatternArg {
    /// R1 = R_direct (no split model).
    Total,
    /// Binary checkerboard of period P (squares P/2).
    Checker,
    /// Binary stripes of period P.
    Stripes,
    /// Sinusoid of period P.
    Sinusoid,
}

impl PatternArg {
    /// The pattern whose split is modelled; `None` for `total`.
    pub fn kind(self) -> Option<PatternKind> {
        match self {
            PatternArg::Total => None,
            PatternArg::Checker => Some(PatternKind::Checker),
            PatternArg::Stripes => Some(PatternKind::Stripes),
            PatternArg::Sinusoid => Some(PatternKind::Sinusoid),
        }
    }
}

/// Fit a two-layer model (a slab of --thickness-mm over a semi-infinite layer) to one profile.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// The profile CSV (`x_mm,L[,stderr]` or `r_mm,R_per_mm2[,stderr]`; the header gives the
    /// geometry).
    #[arg(
        long,
        value_name = "FILE",
        required_unless_present = "session",
        conflicts_with = "session"
    )]
    pub profile: Option<PathBuf>,
    /// A captured session folder: fit its profile-<channel>.csv files with the region totals
    /// and the [fit] settings its manifest records (the flags below override them); writes
    /// fit.json and fit-<channel>.svg into --out (default: the session folder, whose previous
    /// fit is then kept in previous/<n>/ and recorded in its manifest and the new fit.json).
    #[arg(long, value_name = "DIR")]
    pub session: Option<PathBuf>,
    /// The profile's geometry; must agree with the file's header if given.
    #[arg(long, value_enum)]
    pub geometry: Option<GeometryArg>,
    /// R_direct: the top layer's total reflectance (from the separation).
    #[arg(
        long = "direct",
        value_name = "R1",
        required_unless_present = "session"
    )]
    pub direct: Option<f64>,
    /// R_indirect: the light that crossed the top layer (from the separation).
    #[arg(
        long = "indirect",
        value_name = "RIND",
        required_unless_present = "session"
    )]
    pub indirect: Option<f64>,
    /// Relative refractive index of both layers against air (skin ≈ 1.4).
    #[arg(long, value_name = "N", required_unless_present = "session")]
    pub eta: Option<f64>,
    /// Thickness of the top layer, mm.
    #[arg(long, value_name = "D")]
    pub thickness_mm: Option<f64>,
    /// The pattern period on the subject, mm (recorded in fit.json; with --pattern the
    /// refinement constrains the model's split at this period to --direct / --indirect).
    #[arg(long, value_name = "P")]
    pub period_mm: Option<f64>,
    /// The pattern of the separation that gave --direct / --indirect: the refinement then fits
    /// the model whose split at --period-mm matches them (default: total, R1 = R_direct).
    #[arg(long, value_enum, requires = "period_mm", conflicts_with = "session")]
    pub pattern: Option<PatternArg>,
    /// Model the split as the rig's max/min made it: the pattern shown at N equal shifts per
    /// axis and, with --lsf, blurred by the optics that LSF implies. Without it: the ideal
    /// split (continuous shifts, no blur).
    #[arg(
        long,
        value_name = "N",
        requires = "pattern",
        conflicts_with = "session"
    )]
    pub shifts: Option<usize>,
    /// The projected line's width on the subject, mm, divided out of --lsf for the split's
    /// blur (the LSF contains the line's own width; the separation's pattern does not).
    #[arg(
        long,
        value_name = "W",
        requires = "shifts",
        conflicts_with = "session"
    )]
    pub line_width_mm: Option<f64>,
    /// A line spread function (`x_mm,L[,stderr]`, e.g. lsf-<C>.csv; any normalisation): the
    /// model is convolved with it and fitted to the whole profile (line profiles only).
    #[arg(long, value_name = "FILE", conflicts_with = "session")]
    pub lsf: Option<PathBuf>,
    /// Drop samples within this many top-layer mean free paths of the source from the
    /// refinement (default: 0 with --lsf, else 1).
    #[arg(long, value_name = "K")]
    pub exclude_mean_free_paths: Option<f64>,
    /// Boundary model of every dipole and slab.
    #[arg(long, value_enum)]
    pub boundary: Option<BoundaryArg>,
    /// Far region of the seed: outer:F (|x| beyond (1 − F)·extent; default outer:0.6667),
    /// below-peak:F (value ≤ F·peak), decades:F (the lower F of the decades spanned),
    /// beyond-mm:X.
    #[arg(long, value_name = "SPEC")]
    pub far_region: Option<String>,
    /// Extra passes of seed steps 2–5 towards their fixed point (0: the plain seed).
    #[arg(long, value_name = "N")]
    pub fixed_point_iterations: Option<usize>,
    /// Skip the joint refinement (report the seed only).
    #[arg(long)]
    pub no_refine: bool,
    /// A transport table (`skinrig model table build`): after the diffusion refinement, fit
    /// the Monte Carlo transport model from it (line profiles; the table's η must be --eta).
    #[arg(long, value_name = "FILE", conflicts_with = "session")]
    pub transport_table: Option<PathBuf>,
    /// Henyey–Greenstein g of the medium, for the transport stage (must be the table's).
    #[arg(
        long,
        value_name = "G",
        default_value_t = 0.9,
        requires = "transport_table"
    )]
    pub g: f64,
    /// The profile's samples are averages over bins of this width (mm) centred on their
    /// positions (a Monte Carlo line tally), for the transport stage; without it they are
    /// point values (an --lsf holds the camera's own bin).
    #[arg(long, value_name = "MM", requires = "transport_table")]
    pub bin_mm: Option<f64>,
    /// Folder for fit.json and fit.svg: a new or empty one (created if needed; one holding
    /// files is refused); without it only stdout is written.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

pub fn run(a: FitArgs) -> Result<()> {
    if let Some(dir) = &a.session {
        return run_session(dir, &a);
    }
    let (Some(path), Some(direct), Some(indirect), Some(eta)) =
        (&a.profile, a.direct, a.indirect, a.eta)
    else {
        bail!("--profile, --direct, --indirect and --eta are required without --session");
    };
    if let Some(dir) = &a.out {
        skinrig::io::check_output_dir(dir).context("--out")?;
    }
    let name = path.display().to_string();
    let text = skinrig::io::read_text_limited(path, "profile", skinrig::io::MAX_TABLE_BYTES)?;
    let profile = Profile::parse_csv(&text, &name)?;
    if let Some(g) = a.geometry {
        let g = Geometry::from(g);
        if g != profile.geometry() {
            bail!(
                "--geometry {} disagrees with {name}, whose header `{}` makes it a {} profile",
                g.name(),
                {
                    let (p, v) = profile.geometry().columns();
                    format!("{p},{v}")
                },
                profile.geometry().name()
            );
        }
    }
    let totals = Totals::new(direct, indirect).context("--direct / --indirect")?;
    let mut settings = SeedSettings {
        eta,
        thickness_mm: a.thickness_mm.unwrap_or(0.5),
        boundary: a.boundary.unwrap_or(BoundaryArg::Classical).into(),
        period_mm: a.period_mm,
        ..SeedSettings::default()
    };
    if let Some(f) = &a.far_region {
        settings.far_region = f.parse::<FarRegion>().context("--far-region")?;
    }
    if let Some(n) = a.fixed_point_iterations {
        settings.max_fixed_point_iterations = n;
    }
    if let Some(k) = a.exclude_mean_free_paths {
        settings.exclude_mean_free_paths = k;
    }
    settings.validate().context("fit settings")?;
    let inputs = refine_inputs(&a)?;
    let sd =
        seed(&profile, totals, &settings).with_context(|| format!("seed procedure on {name}"))?;
    let rf = if a.no_refine {
        None
    } else {
        Some(
            refine_with(&profile, totals, &sd, &settings, &inputs)
                .with_context(|| format!("refinement on {name}"))?,
        )
    };
    let tr = match &a.transport_table {
        Some(path) => {
            let table = super::table::read_table(path).context("--transport-table")?;
            let start = rf
                .as_ref()
                .and_then(|r| r.estimate)
                .or(sd.estimate)
                .map(|e| (e.top.sigma_s_prime_per_mm, e.bottom.sigma_s_prime_per_mm))
                .unwrap_or_else(|| {
                    let [(a1, b1), (a2, b2), ..] = table.ranges(settings.thickness_mm);
                    ((a1 * b1).sqrt(), (a2 * b2).sqrt())
                });
            let ti = TransportInputs {
                table: &table,
                g: a.g,
                bin_mm: a.bin_mm,
            };
            Some(
                refine_transport(&profile, totals, start, &settings, &inputs, ti)
                    .with_context(|| format!("transport stage on {name}"))?,
            )
        }
        None => None,
    };
    let report = FitReport::new(&profile, &settings, &sd, rf.as_ref()).with_transport(tr.as_ref());
    let plot = svg_with(&profile, &settings, &sd, rf.as_ref(), inputs.lsf.as_ref());
    let mut json = serde_json::to_string_pretty(&report).context("cannot serialise fit.json")?;
    json.push('\n');
    if let Some(dir) = &a.out {
        skinrig::io::claim_output_dir(dir).context("--out")?;
        let jp = dir.join("fit.json");
        skinrig::io::write_text(&jp, &json)
            .with_context(|| format!("cannot write {}", jp.display()))?;
        let sp = dir.join("fit.svg");
        skinrig::io::write_text(&sp, &plot)
            .with_context(|| format!("cannot write {}", sp.display()))?;
    }
    emit(&json)?;
    if report.layers_from == "none" {
        return Err(super::NoResult(format!(
            "no estimate for {name}: no stage (seed, refinement, transport) gave both layers (fit.json's stages and problems say why)"
        ))
        .into());
    }
    Ok(())
}

/// Most shifts per axis `--shifts` takes (the checker's set is N², and building the split's
/// weights costs ~N² per position).
const MAX_SHIFTS: usize = 64;

/// --lsf, --pattern/--period-mm and --exclude-mean-free-paths as the refinement's inputs.
fn refine_inputs(a: &FitArgs) -> Result<RefineInputs> {
    let lsf = match &a.lsf {
        Some(path) => {
            let name = path.display().to_string();
            let text = skinrig::io::read_text_limited(path, "LSF", skinrig::io::MAX_TABLE_BYTES)?;
            // The profile's errors name the file; the flag says which input it was.
            let p = Profile::parse_csv(&text, &name).context("--lsf")?;
            Some(RefineInputs::lsf_from_profile(&p).with_context(|| format!("--lsf {name}"))?)
        }
        None => None,
    };
    let kind = a.pattern.and_then(PatternArg::kind);
    if a.shifts.is_some() && kind.is_none() {
        bail!("--shifts models a pattern's split: it needs --pattern checker|stripes|sinusoid");
    }
    if a.line_width_mm.is_some() && a.lsf.is_none() {
        bail!("--line-width-mm is divided out of --lsf: give --lsf too");
    }
    let response = match (kind, a.period_mm, a.shifts) {
        (Some(k), Some(p), Some(n)) => {
            if !(1..=MAX_SHIFTS).contains(&n) {
                bail!("--shifts must be in 1..={MAX_SHIFTS} (per axis), got {n}");
            }
            let offsets = SeparationResponse::equal_offsets(k, n);
            let width = a.line_width_mm.unwrap_or(0.0);
            if !(width.is_finite() && width >= 0.0) {
                bail!(
                    "--line-width-mm must be finite and ≥ 0, got {}",
                    skinrig::num::Num(width)
                );
            }
            let r = SampledGeometry::new(k, p, &offsets)
                .and_then(|g| g.blurred_through(lsf.as_ref(), width));
            Some(r.context("--period-mm / --shifts")?)
        }
        (Some(k), Some(p), None) => Some(SeparationResponse::new(k, p).context("--period-mm")?),
        (Some(_), None, _) => bail!("--pattern needs --period-mm"),
        (None, ..) => None,
    };
    Ok(RefineInputs {
        lsf,
        response,
        exclude_mean_free_paths: a.exclude_mean_free_paths,
        noise: None,
    })
}

/// `skinrig fit --session DIR`: the session's own profiles, totals and [fit] settings, with the
/// flags given overriding them.
fn run_session(dir: &std::path::Path, a: &FitArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| dir.to_path_buf());
    let fit = skinrig::session::fit_step::refit_session(dir, &out, |cfg| {
        if a.eta.is_some() {
            cfg.eta = a.eta;
        }
        if a.thickness_mm.is_some() {
            cfg.thickness_mm = a.thickness_mm;
        }
        if let Some(b) = a.boundary {
            let b: skinrig::model::Boundary = b.into();
            cfg.boundary = Some(skinrig::fit::report::boundary_name(b).to_string());
        }
        if a.far_region.is_some() {
            cfg.far_region = a.far_region.clone();
        }
        if a.no_refine {
            cfg.refine = false;
        }
        if a.pattern == Some(PatternArg::Total) {
            cfg.split = "total".into();
        }
    })
    .with_context(|| format!("fit of session {}", dir.display()))?;
    let mut json = serde_json::to_string_pretty(&fit).context("cannot serialise fit.json")?;
    json.push('\n');
    emit(&json)?;
    let fitted = fit
        .regions
        .iter()
        .flat_map(|r| &r.channels)
        .any(|c| c.fit.as_ref().is_some_and(|f| f.layers_from != "none"));
    if !fitted {
        return Err(super::NoResult(format!(
            "no estimate in any channel of {}: fit.json was written; its stages and problems say why",
            out.display()
        ))
        .into());
    }
    Ok(())
}
