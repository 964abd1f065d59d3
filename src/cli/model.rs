//! `skinrig model`: evaluate the diffusion models and the Monte Carlo reference from the command
//! line (profiles as CSV, totals and inversions as JSON), run the stress sweep, and compare the
//! diffusion models against the Monte Carlo on the published skin parameters.

use std::fmt::Write as _;
use std::io::Write as _;

use anyhow::{bail, ensure, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{json, Value};
use skinrig::model::invariants::{invariants, Invariant};
use skinrig::model::inverse::{dipole_albedo, slab_transmittance_from_reflectance};
use skinrig::model::mc::{self, Grid, Layer, McConfig, McResult, Profile};
use skinrig::model::special::gauss_legendre;
use skinrig::model::stress::{stress, StressConfig, StressPoint, WorstCase};
use skinrig::model::{Boundary, Dipole, Medium, Slab, TwoLayer, TwoLayerDiffusion};
use skinrig::num::Num;

#[derive(Debug, Args)]
pub struct ModelArgs {
    #[command(subcommand)]
    pub command: ModelCommand,
}

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Print a profile as CSV: R(r) (point source) or L(x) (line source) at START:STOP:STEP.
    Profile(ProfileArgs),
    /// Print the total reflectance and transmittance as JSON.
    Total(TotalArgs),
    /// Recover the reduced albedo α' from a total reflectance (JSON).
    Invert(InvertArgs),
    /// Run the stress sweep and print each check's worst case.
    Stress(StressArgs),
    /// Dipole and two-layer models (Kubelka–Munk and exact) against the Monte Carlo on the
    /// published skin parameters, band by band in radius.
    Compare(CompareArgs),
    /// Transport tables from the Monte Carlo: build, show, check against a direct run.
    Table(super::table::TableArgs),
}

pub fn run(a: ModelArgs) -> Result<()> {
    match a.command {
        ModelCommand::Profile(p) => profile(p),
        ModelCommand::Total(t) => total(t),
        ModelCommand::Invert(i) => invert(i),
        ModelCommand::Stress(s) => stress_cmd(s),
        ModelCommand::Compare(c) => compare(c),
        ModelCommand::Table(t) => super::table::run(t),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModelKind {
    /// Semi-infinite dipole (Jensen et al. 2001).
    Dipole,
    /// Slab of --thickness-mm (Donner & Jensen 2005).
    Multipole,
    /// Multipole slab of --thickness-mm over a semi-infinite dipole (layer 2), Kubelka–Munk.
    TwoLayer,
    /// Exact two-layer diffusion (Kienle et al. 1998): top layer of --thickness-mm over layer 2.
    TwoLayerExact,
    /// Monte Carlo: semi-infinite, a slab (--thickness-mm), or a slab over layer 2.
    Mc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BoundaryArg {
    /// Extrapolated boundary, polynomial Fdr, R = J.
    Classical,
    /// Exact Fresnel moments, R = c_φ·φ + c_J·J.
    PartialCurrent,
}

impl From<BoundaryArg> for Boundary {
    fn from(b: BoundaryArg) -> Self {
        match b {
            BoundaryArg::Classical => Boundary::Classical,
            BoundaryArg::PartialCurrent => Boundary::PartialCurrent,
        }
    }
}

fn boundary_name(b: Boundary) -> &'static str {
    match b {
        Boundary::Classical => "classical",
        Boundary::PartialCurrent => "partial-current",
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Geometry {
    /// Pencil beam: R(r) in 1/mm².
    Point,
    /// Line source: L(x) in 1/mm.
    Line,
}

/// The medium flags shared by `profile` and `total`.
#[derive(Debug, Args)]
pub struct MediumArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub model: ModelKind,
    /// Absorption σa of the (top) layer, 1/mm.
    #[arg(long)]
    pub sigma_a_per_mm: f64,
    /// Reduced scattering σ's of the (top) layer, 1/mm.
    #[arg(long)]
    pub sigma_s_prime_per_mm: f64,
    /// Henyey–Greenstein g, Monte Carlo only (σs = σ's/(1 − g)); default 0.9.
    #[arg(long)]
    pub g: Option<f64>,
    /// Relative refractive index n_inside/n_outside of the (top) layer, in [0.5, 2.5].
    #[arg(long)]
    pub eta: f64,
    /// Boundary variant of the diffusion models.
    #[arg(long, value_enum, default_value = "classical")]
    pub boundary: BoundaryArg,
    /// Thickness of the slab / top layer, mm (multipole and two-layer; optional for mc).
    #[arg(long)]
    pub thickness_mm: Option<f64>,
    /// Absorption σa of the semi-infinite layer 2, 1/mm (two-layer, mc).
    #[arg(long)]
    pub layer2_sigma_a_per_mm: Option<f64>,
    /// Reduced scattering σ's of layer 2, 1/mm (two-layer, mc).
    #[arg(long)]
    pub layer2_sigma_s_prime_per_mm: Option<f64>,
    /// η of layer 2 (default: --eta).
    #[arg(long)]
    pub layer2_eta: Option<f64>,
    /// Monte Carlo photons (default 100000).
    #[arg(long)]
    pub photons: Option<u64>,
    /// Monte Carlo seed (default 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Monte Carlo transport-step budget (default 2000000000); a run estimated above it by a
    /// pilot is refused before it starts, and a run that reaches it stops with an error.
    #[arg(long)]
    pub max_steps: Option<u64>,
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct ProfileArgs {
    #[command(flatten)]
    pub medium: MediumArgs,
    /// Sample positions START:STOP:STEP in mm (r for point, x for line), STOP included.
    #[arg(long, visible_alias = "x-mm", value_parser = parse_range)]
    pub r_mm: RangeSpec,
    /// Point (pencil beam, R(r)) or line source (L(x)).
    #[arg(long, value_enum, default_value = "point")]
    pub geometry: Geometry,
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct TotalArgs {
    #[command(flatten)]
    pub medium: MediumArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InvertKind {
    /// Semi-infinite medium: α' from R alone.
    Dipole,
    /// Slab of given σ't and thickness: α' and T.
    Multipole,
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct InvertArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub model: InvertKind,
    /// Total diffuse reflectance to invert, in [0, 1].
    #[arg(long)]
    pub total_r: f64,
    /// Relative refractive index n_inside/n_outside, in [0.5, 2.5].
    #[arg(long)]
    pub eta: f64,
    /// Boundary variant.
    #[arg(long, value_enum, default_value = "classical")]
    pub boundary: BoundaryArg,
    /// Reduced extinction σ't = σa + σ's, 1/mm (required for multipole; for the dipole it only
    /// adds σa and σ's to the output).
    #[arg(long)]
    pub sigma_t_prime_per_mm: Option<f64>,
    /// Slab thickness, mm (multipole).
    #[arg(long)]
    pub thickness_mm: Option<f64>,
}

#[derive(Debug, Args)]
pub struct StressArgs {
    /// JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Grid points per axis (default 7, the documented sweep; the run time grows as its 4th
    /// power).
    #[arg(long, default_value_t = 7)]
    pub points_per_axis: usize,
    /// Multipole tolerance.
    #[arg(long, default_value_t = 1e-6)]
    pub tolerance: f64,
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Photons per Monte Carlo case (9 cases).
    #[arg(long, default_value_t = 40_000)]
    pub photons: u64,
    /// Monte Carlo seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// η of every layer (the published parameters are for 1.3).
    #[arg(long, default_value_t = 1.3)]
    pub eta: f64,
    /// Henyey–Greenstein g of the Monte Carlo (σ's fixed, σs = σ's/(1 − g)).
    #[arg(long, default_value_t = 0.9)]
    pub g: f64,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
    /// Thickness of the two-layer cases' top layer, mm.
    #[arg(long, default_value_t = TOP_THICKNESS_MM)]
    pub thickness_mm: f64,
    /// Reduced scattering of the two-layer cases' top layer, 1/mm.
    #[arg(long, default_value_t = TOP_SIGMA_S_PRIME)]
    pub top_sigma_s_prime_per_mm: f64,
    /// Absorption of the two-layer cases' top layer, 1/mm.
    #[arg(long, default_value_t = TOP_SIGMA_A)]
    pub top_sigma_a_per_mm: f64,
    /// Reduced scattering of the two-layer cases' bottom layer in every channel, 1/mm
    /// (default: Skin1's per channel).
    #[arg(long)]
    pub bottom_sigma_s_prime_per_mm: Option<f64>,
    /// Only the two-layer cases (skips the six one-layer ones).
    #[arg(long)]
    pub two_layer_only: bool,
}

// ----------------------------------------------------------------------------------------------
// START:STOP:STEP

/// Sample positions parsed from `START:STOP:STEP`.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeSpec {
    pub start: f64,
    pub stop: f64,
    pub step: f64,
    pub points: Vec<f64>,
}

/// Most samples one `--r-mm` may ask for.
const MAX_SAMPLES: usize = 1_000_000;

fn parse_range(s: &str) -> std::result::Result<RangeSpec, String> {
    let parts: Vec<&str> = s.split(':').collect();
    if parts.len() != 3 {
        return Err(format!(
            "expected START:STOP:STEP in mm (three numbers separated by ':'), got {} part(s)",
            parts.len()
        ));
    }
    let num = |name: &str, t: &str| -> std::result::Result<f64, String> {
        let v: f64 = t
            .trim()
            .parse()
            .map_err(|_| format!("{name} `{t}` is not a number"))?;
        if !v.is_finite() {
            return Err(format!("{name} = {v} must be finite"));
        }
        Ok(v)
    };
    let start = num("START", parts[0])?;
    let stop = num("STOP", parts[1])?;
    let step = num("STEP", parts[2])?;
    if start < 0.0 {
        return Err(format!("START = {} must be at least 0", Num(start)));
    }
    if stop < start {
        return Err(format!(
            "STOP = {} is below START = {}: the range is inverted",
            Num(stop),
            Num(start)
        ));
    }
    if step <= 0.0 {
        return Err(format!("STEP = {} must be greater than 0", Num(step)));
    }
    let n = ((stop - start) / step * (1.0 + 1e-12) + 1e-9).floor() + 1.0;
    if n > MAX_SAMPLES as f64 {
        return Err(format!(
            "{} samples is more than the {MAX_SAMPLES} allowed; use a larger STEP",
            Num(n)
        ));
    }
    let points = (0..n as usize).map(|i| start + step * i as f64).collect();
    Ok(RangeSpec {
        start,
        stop,
        step,
        points,
    })
}

// ----------------------------------------------------------------------------------------------
// Building the model from the flags

enum Built {
    Dipole(Dipole),
    Slab(Slab),
    TwoLayer(Box<TwoLayer>),
    TwoLayerExact(Box<TwoLayerDiffusion>),
    Mc { config: McConfig, shape: McShape },
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum McShape {
    SemiInfinite,
    Slab,
    TwoLayer,
}

fn check_thickness(d: f64) -> Result<f64> {
    ensure!(
        d.is_finite() && d > 0.0,
        "--thickness-mm = {} must be finite and greater than 0",
        Num(d)
    );
    Ok(d)
}

fn layer2(a: &MediumArgs) -> Result<Option<Medium>> {
    match (a.layer2_sigma_a_per_mm, a.layer2_sigma_s_prime_per_mm) {
        (None, None) => {
            ensure!(
                a.layer2_eta.is_none(),
                "--layer2-eta needs --layer2-sigma-a-per-mm and --layer2-sigma-s-prime-per-mm"
            );
            Ok(None)
        }
        (Some(sa), Some(ss)) => Medium::new(sa, ss, a.layer2_eta.unwrap_or(a.eta))
            .map(Some)
            .context(
                "layer 2 (--layer2-sigma-a-per-mm, --layer2-sigma-s-prime-per-mm, --layer2-eta)",
            ),
        _ => bail!("layer 2 needs both --layer2-sigma-a-per-mm and --layer2-sigma-s-prime-per-mm"),
    }
}

fn build(a: &MediumArgs) -> Result<Built> {
    let top = Medium::new(a.sigma_a_per_mm, a.sigma_s_prime_per_mm, a.eta)
        .context("medium (--sigma-a-per-mm, --sigma-s-prime-per-mm, --eta)")?;
    let bottom = layer2(a)?;
    let boundary: Boundary = a.boundary.into();
    if a.model != ModelKind::Mc {
        for (flag, given) in [
            ("--g", a.g.is_some()),
            ("--photons", a.photons.is_some()),
            ("--seed", a.seed.is_some()),
            ("--max-steps", a.max_steps.is_some()),
        ] {
            ensure!(!given, "{flag} is only used by --model mc");
        }
    }
    let no_layer2 = |what: &str| -> Result<()> {
        ensure!(
            bottom.is_none(),
            "--layer2-* flags are for --model two-layer, two-layer-exact or mc, not {what}"
        );
        Ok(())
    };
    match a.model {
        ModelKind::Dipole => {
            ensure!(
                a.thickness_mm.is_none(),
                "--thickness-mm is not used by --model dipole (semi-infinite); use --model multipole for a slab"
            );
            no_layer2("dipole")?;
            Ok(Built::Dipole(Dipole::new(top, boundary)?))
        }
        ModelKind::Multipole => {
            no_layer2("multipole")?;
            let d = a
                .thickness_mm
                .context("--model multipole needs --thickness-mm (the slab's thickness)")?;
            Ok(Built::Slab(Slab::new(top, check_thickness(d)?, boundary)?))
        }
        ModelKind::TwoLayer => {
            let d = a
                .thickness_mm
                .context("--model two-layer needs --thickness-mm (the top layer's thickness)")?;
            let m2 = bottom.context(
                "--model two-layer needs layer 2: --layer2-sigma-a-per-mm and --layer2-sigma-s-prime-per-mm",
            )?;
            // Tissue on tissue: the interface sees η1/η2, not air.
            Ok(Built::TwoLayer(Box::new(TwoLayer::index_matched(
                top,
                check_thickness(d)?,
                m2,
                boundary,
            )?)))
        }
        ModelKind::TwoLayerExact => {
            let d = a.thickness_mm.context(
                "--model two-layer-exact needs --thickness-mm (the top layer's thickness)",
            )?;
            let m2 = bottom.context(
                "--model two-layer-exact needs layer 2: --layer2-sigma-a-per-mm and --layer2-sigma-s-prime-per-mm",
            )?;
            // Each η against air; the interface uses their ratio.
            Ok(Built::TwoLayerExact(Box::new(TwoLayerDiffusion::new(
                top,
                check_thickness(d)?,
                m2,
                boundary,
            )?)))
        }
        ModelKind::Mc => {
            let g = a.g.unwrap_or(0.9);
            let layer = |m: &Medium, d: Option<f64>| {
                Layer::from_reduced(m.sigma_a_per_mm, m.sigma_s_prime_per_mm, g, m.eta, d)
                    .context("--g")
            };
            let (layers, shape) = match (a.thickness_mm, bottom) {
                (None, None) => (vec![layer(&top, None)?], McShape::SemiInfinite),
                (Some(d), None) => (vec![layer(&top, Some(check_thickness(d)?))?], McShape::Slab),
                (Some(d), Some(m2)) => (
                    vec![layer(&top, Some(check_thickness(d)?))?, layer(&m2, None)?],
                    McShape::TwoLayer,
                ),
                (None, Some(_)) => bail!(
                    "--model mc with layer 2 needs --thickness-mm (the top layer's thickness)"
                ),
            };
            let mut config = McConfig::new(layers);
            config.photons = a.photons.unwrap_or(100_000);
            config.seed = a.seed.unwrap_or(1);
            if let Some(m) = a.max_steps {
                config.max_steps = m;
            }
            config.validate()?;
            Ok(Built::Mc { config, shape })
        }
    }
}

// ----------------------------------------------------------------------------------------------
// profile

/// Fine MC bins and, for each requested position, the bin index range that makes up its window
/// [max(0, p − STEP/2), p + STEP/2).
fn mc_windows(r: &RangeSpec) -> Result<(Grid, Vec<(usize, usize)>)> {
    let half = r.step / 2.0;
    let k = r.start / half;
    // Exact windows when START is a multiple of STEP/2; otherwise 20 bins a step, window edges
    // snapped to within STEP/40.
    let w = if (k - k.round()).abs() < 1e-9 {
        half
    } else {
        r.step / 20.0
    };
    let mut idx = Vec::with_capacity(r.points.len());
    for &p in &r.points {
        let i0 = ((p - half).max(0.0) / w).round() as usize;
        let i1 = (((p + half) / w).round() as usize).max(i0 + 1);
        idx.push((i0, i1));
    }
    let bins = idx.last().map_or(1, |&(_, i1)| i1);
    ensure!(
        bins <= 200_000,
        "--r-mm asks for {bins} Monte Carlo bins (more than 200000); use a larger STEP or a smaller STOP"
    );
    Ok((
        Grid::Linear {
            max_mm: bins as f64 * w,
            bins,
        },
        idx,
    ))
}

/// Average of a binned profile over bins [i0, i1), weighted by bin measure, and its standard
/// error (bins combined in quadrature).
fn window_average(p: &Profile, (i0, i1): (usize, usize)) -> (f64, f64) {
    let mut sum = 0.0;
    let mut var = 0.0;
    let mut measure = 0.0;
    for i in i0..i1.min(p.value.len()) {
        sum += p.value[i] * p.measure[i];
        var += (p.stderr[i] * p.measure[i]).powi(2);
        measure += p.measure[i];
    }
    if measure > 0.0 {
        (sum / measure, var.sqrt() / measure)
    } else {
        (f64::NAN, f64::NAN)
    }
}

fn profile(a: ProfileArgs) -> Result<()> {
    let built = build(&a.medium)?;
    let thin = match &built {
        Built::Slab(s) => thin_note(s.is_thin(), s.medium(), s.thickness_mm()),
        Built::TwoLayer(m) => {
            thin_note(m.top().is_thin(), m.top().medium(), m.top().thickness_mm())
        }
        Built::TwoLayerExact(m) => thin_note(!m.source_in_top(), m.top(), m.thickness_mm()),
        _ => Value::Null,
    };
    if let Some(why) = thin.as_str() {
        tracing::warn!("{why}");
    }
    let line = a.geometry == Geometry::Line;
    let pos = if line { "x_mm" } else { "r_mm" };
    let unit = if line { "per_mm" } else { "per_mm2" };
    let rv = if line { "L" } else { "R" };
    let mut out = String::new();
    match built {
        Built::Dipole(d) => {
            writeln!(out, "{pos},{rv}_{unit}")?;
            for &p in &a.r_mm.points {
                let v = if line {
                    d.line_profile(p)
                } else {
                    d.reflectance_r(p)
                };
                writeln!(out, "{p},{v}")?;
            }
        }
        Built::Slab(s) => {
            writeln!(out, "{pos},{rv}_{unit},T_{unit}")?;
            for &p in &a.r_mm.points {
                let (r, t) = if line {
                    (s.line_reflectance(p), s.line_transmittance(p))
                } else {
                    (s.reflectance_r(p), s.transmittance_r(p))
                };
                writeln!(out, "{p},{r},{t}")?;
            }
        }
        Built::TwoLayer(m) => {
            writeln!(out, "{pos},{rv}_{unit}")?;
            for &p in &a.r_mm.points {
                let v = if line {
                    m.line_profile(p)
                } else {
                    m.profile(p)
                };
                writeln!(out, "{p},{v}")?;
            }
        }
        Built::TwoLayerExact(m) => {
            writeln!(out, "{pos},{rv}_{unit}")?;
            for &p in &a.r_mm.points {
                let v = if line {
                    m.line_profile(p)
                } else {
                    m.profile(p)
                };
                writeln!(out, "{p},{v}")?;
            }
        }
        Built::Mc { mut config, shape } => {
            let (grid, windows) = mc_windows(&a.r_mm)?;
            config.radial_grid = grid;
            config.line_grid = grid;
            let res = mc::run(&config)?;
            let (rp, tp) = if line {
                (&res.reflectance_line, &res.transmittance_line)
            } else {
                (&res.reflectance_profile, &res.transmittance_profile)
            };
            if shape == McShape::Slab {
                writeln!(out, "{pos},{rv}_{unit},stderr,T_{unit},T_stderr")?;
            } else {
                writeln!(out, "{pos},{rv}_{unit},stderr")?;
            }
            for (&p, &w) in a.r_mm.points.iter().zip(&windows) {
                let (v, se) = window_average(rp, w);
                if shape == McShape::Slab {
                    let (t, tse) = window_average(tp, w);
                    writeln!(out, "{p},{v},{se},{t},{tse}")?;
                } else {
                    writeln!(out, "{p},{v},{se}")?;
                }
            }
        }
    }
    emit(&out)
}

// ----------------------------------------------------------------------------------------------
// total

/// Why a (top) layer thinner than its transport mean free path is outside diffusion theory;
/// `null` when it is not (docs/models.md, "Invariants").
fn thin_note(thin: bool, m: &Medium, thickness_mm: f64) -> Value {
    if !thin {
        return Value::Null;
    }
    json!(format!(
        "the (top) layer is thinner than its transport mean free path (l = 1/σ't = {:.4} mm > d = {thickness_mm} mm): diffusion does not hold there; the values come from the thin-layer split of docs/models.md (the share σ't·d = {:.4} of the light scatters as in diffusion, the rest passes unscattered), not from the physics",
        m.mean_free_path_mm(),
        m.sigma_t_prime_per_mm() * thickness_mm
    ))
}

fn total(a: TotalArgs) -> Result<()> {
    let b: Boundary = a.medium.boundary.into();
    let v = match build(&a.medium)? {
        Built::Dipole(d) => json!({
            "model": "dipole", "boundary": boundary_name(b),
            "R": d.total_reflectance(), "T": Value::Null,
        }),
        Built::Slab(s) => json!({
            "model": "multipole", "boundary": boundary_name(b),
            "R": s.total_reflectance(), "T": s.total_transmittance(),
            "T_on_axis": s.transmittance_on_axis(), "thin_regime": s.is_thin(),
            "interacting_fraction": s.interacting_fraction(),
            "outside_validity": thin_note(s.is_thin(), s.medium(), s.thickness_mm()),
        }),
        Built::TwoLayer(m) => json!({
            "model": "two-layer", "boundary": boundary_name(b),
            "R": m.total_reflectance(), "T": Value::Null,
            "R_direct": m.direct_reflectance(), "R_indirect": m.indirect_reflectance(),
            "thin_regime": m.top().is_thin(), "interacting_fraction": m.interacting_fraction(),
            "outside_validity": thin_note(m.top().is_thin(), m.top().medium(), m.top().thickness_mm()),
        }),
        Built::TwoLayerExact(m) => json!({
            "model": "two-layer-exact", "boundary": boundary_name(b),
            "R": m.total_reflectance(), "T": Value::Null,
            "source_depth_mm": m.source_depth_mm(), "source_in_top": m.source_in_top(),
            "thin_regime": !m.source_in_top(),
            "outside_validity": thin_note(!m.source_in_top(), m.top(), m.thickness_mm()),
        }),
        Built::Mc { config, shape } => {
            let r: McResult = mc::run(&config)?;
            let semi = shape != McShape::Slab;
            json!({
                "model": "mc",
                "R": r.diffuse_reflectance.mean,
                "R_stderr": r.diffuse_reflectance.stderr,
                "T": if semi { Value::Null } else { json!(r.transmittance.mean) },
                "T_stderr": if semi { Value::Null } else { json!(r.transmittance.stderr) },
                "specular": r.specular,
                "photons": r.photons,
                "seed": r.seed,
                "g": config.layers[0].g,
            })
        }
    };
    emit(&(serde_json::to_string_pretty(&v)? + "\n"))
}

// ----------------------------------------------------------------------------------------------
// invert

fn invert(a: InvertArgs) -> Result<()> {
    let b: Boundary = a.boundary.into();
    let v = match a.model {
        InvertKind::Dipole => {
            ensure!(
                a.thickness_mm.is_none(),
                "--thickness-mm is not used by --model dipole (semi-infinite); use --model multipole"
            );
            let albedo = dipole_albedo(a.total_r, a.eta, b).context("--total-r")?;
            let mut v = json!({
                "model": "dipole", "boundary": boundary_name(b),
                "total_r": a.total_r, "albedo": albedo, "T": Value::Null,
            });
            if let Some(st) = a.sigma_t_prime_per_mm {
                ensure!(
                    st.is_finite() && st > 0.0,
                    "--sigma-t-prime-per-mm = {} must be finite and greater than 0",
                    Num(st)
                );
                v["sigma_a_per_mm"] = json!((1.0 - albedo) * st);
                v["sigma_s_prime_per_mm"] = json!(albedo * st);
            }
            v
        }
        InvertKind::Multipole => {
            let st = a.sigma_t_prime_per_mm.context(
                "--model multipole needs --sigma-t-prime-per-mm (the slab's σ't = σa + σ's)",
            )?;
            let d = a
                .thickness_mm
                .context("--model multipole needs --thickness-mm (the slab's thickness)")?;
            let inv = slab_transmittance_from_reflectance(a.total_r, st, d, a.eta, b)
                .context("--total-r")?;
            json!({
                "model": "multipole", "boundary": boundary_name(b),
                "total_r": a.total_r, "albedo": inv.albedo, "T": inv.total_transmittance,
                "sigma_a_per_mm": (1.0 - inv.albedo) * st,
                "sigma_s_prime_per_mm": inv.albedo * st,
            })
        }
    };
    emit(&(serde_json::to_string_pretty(&v)? + "\n"))
}

// ----------------------------------------------------------------------------------------------
// stress

fn stress_cmd(a: StressArgs) -> Result<()> {
    ensure!(
        a.points_per_axis >= 2,
        "--points-per-axis = {} must be at least 2",
        a.points_per_axis
    );
    let cfg = StressConfig {
        points_per_axis: a.points_per_axis,
        tolerance: a.tolerance,
        ..StressConfig::default()
    };
    let rep = stress(&cfg)?;
    let inv = invariants(&cfg)?;
    let mut o = String::new();
    let checks: [(&str, &str, &WorstCase); 7] = [
        (
            "dipole_total_vs_integral",
            "relative",
            &rep.dipole_total_vs_integral,
        ),
        (
            "dipole_profile_transform",
            "relative (absolute in R(0) below 1e-9 R(0))",
            &rep.dipole_profile_transform,
        ),
        (
            "dipole_line_transform",
            "relative (absolute in L(0) below 1e-9 L(0))",
            &rep.dipole_line_transform,
        ),
        (
            "slab_pairs_vs_more_pairs",
            "in units of tolerance·S (must be <= 1)",
            &rep.slab_pairs_vs_more_pairs,
        ),
        (
            "slab_images_vs_transform",
            "in units of S",
            &rep.slab_images_vs_transform,
        ),
        (
            "dipole_inverse_round_trip",
            "relative",
            &rep.dipole_inverse_round_trip,
        ),
        (
            "slab_inverse_round_trip",
            "relative",
            &rep.slab_inverse_round_trip,
        ),
    ];
    if a.json {
        let mut m = serde_json::Map::new();
        for (name, unit, w) in checks {
            m.insert(
                name.into(),
                json!({
                    "error": w.error, "unit": unit, "samples": w.samples,
                    "at": w.at.map(point_json),
                }),
            );
        }
        m.insert(
            "invariants".into(),
            Value::Array(
                inv.iter()
                    .map(|i| {
                        json!({
                            "name": i.name, "what": i.what, "unit": i.unit, "bound": i.bound,
                            "holds": i.holds(), "error": i.worst.error,
                            "samples": i.worst.samples, "at": i.worst.at.map(point_json),
                        })
                    })
                    .collect(),
            ),
        );
        m.insert("max_pairs".into(), json!(rep.max_pairs));
        m.insert("violations".into(), json!(rep.violations));
        m.insert("first_violation".into(), json!(rep.first_violation));
        m.insert(
            "config".into(),
            json!({"points_per_axis": cfg.points_per_axis, "tolerance": cfg.tolerance}),
        );
        return emit(&(serde_json::to_string_pretty(&Value::Object(m))? + "\n"));
    }
    writeln!(
 o,
        "# skinrig model stress: {} points per axis, tolerance {:e}; σa {:e}…{:e} /mm, σ's {:e}…{:e} /mm, η {}…{}, d {:e}…{:e} mm and ∞",
        cfg.points_per_axis,
        cfg.tolerance,
        cfg.sigma_a_range_per_mm.0,
        cfg.sigma_a_range_per_mm.1,
        cfg.sigma_s_prime_range_per_mm.0,
        cfg.sigma_s_prime_range_per_mm.1,
        cfg.eta_range.0,
        cfg.eta_range.1,
        cfg.thickness_range_mm.0,
        cfg.thickness_range_mm.1
    )?;
    writeln!(
        o,
        "{:<27} {:>9} {:>8}  {:<40} unit",
        "check", "worst", "samples", "at"
    )?;
    for (name, unit, w) in checks {
        let at = w.at.map_or("-".to_string(), point_text);
        writeln!(
            o,
            "{name:<27} {:>9.2e} {:>8}  {at:<40} {unit}",
            w.error, w.samples
        )?;
    }
    writeln!(o, "max_pairs {}", rep.max_pairs)?;
    writeln!(o, "violations {}", rep.violations)?;
    if let Some(v) = &rep.first_violation {
        writeln!(o, "first_violation {v}")?;
    }
    write_invariants(&mut o, &inv)?;
    emit(&o)
}

/// The invariant table: each invariant's worst case, its bound and whether it holds.
fn write_invariants(o: &mut String, inv: &[Invariant]) -> std::fmt::Result {
    writeln!(
        o,
        "# invariants and limits (error 0 = holds; `holds` compares the worst case with the bound)"
    )?;
    writeln!(
        o,
        "{:<31} {:>9} {:>8} {:>7} {:>5}  {:<58} what (unit)",
        "invariant", "worst", "bound", "samples", "holds", "at"
    )?;
    for i in inv {
        let at = i.worst.at.map_or("-".to_string(), point_text);
        writeln!(
            o,
            "{:<31} {:>9.2e} {:>8.0e} {:>7} {:>5}  {at:<58} {} ({})",
            i.name,
            i.worst.error,
            i.bound,
            i.worst.samples,
            if i.holds() { "yes" } else { "NO" },
            i.what,
            i.unit
        )?;
    }
    let broken = inv.iter().filter(|i| !i.holds()).count();
    writeln!(o, "invariants broken {broken} of {}", inv.len())
}

fn point_text(p: StressPoint) -> String {
    let mut s = format!(
        "{} σa={:.3e} σ's={:.3e} η={:.3}",
        boundary_name(p.boundary),
        p.sigma_a_per_mm,
        p.sigma_s_prime_per_mm,
        p.eta
    );
    if let Some(d) = p.thickness_mm {
        s += &format!(" d={d:.3e}");
    }
    if let Some((a, b)) = p.bottom_per_mm {
        s += &format!(" over {a:.0e}/{b}");
    }
    if let Some(x) = p.position_mm {
        s += &format!(" r={x:.3e}");
    }
    s
}

fn point_json(p: StressPoint) -> Value {
    json!({
        "boundary": boundary_name(p.boundary),
        "sigma_a_per_mm": p.sigma_a_per_mm,
        "sigma_s_prime_per_mm": p.sigma_s_prime_per_mm,
        "eta": p.eta,
        "thickness_mm": p.thickness_mm,
        "position_mm": p.position_mm,
        "bottom_per_mm": p.bottom_per_mm,
    })
}

// ----------------------------------------------------------------------------------------------
// compare

/// Radius bands of the comparison, mm; MC bins are 0.5 mm wide so each band is whole bins.
pub const BANDS_MM: [(f64, f64); 5] = [(0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 5.0), (5.0, 10.0)];
const MC_BIN_MM: f64 = 0.5;

/// Published coefficients (Jensen et al. 2001, 1/mm): (name, σ's RGB, σa RGB).
const SKIN: [(&str, [f64; 3], [f64; 3]); 2] = [
    ("Skin1", [0.74, 0.88, 1.01], [0.032, 0.17, 0.48]),
    ("Skin2", [1.09, 1.59, 1.79], [0.013, 0.070, 0.145]),
];
/// The epidermis-like top layer of the two-layer comparison (the same as `bench_models`):
/// σa = 0.3 /mm, σ's = 4.0 /mm, 0.5 mm thick (l = 0.23 mm, so not the thin-slab regime), over
/// Skin1 of the same channel.
const TOP_SIGMA_A: f64 = 0.3;
const TOP_SIGMA_S_PRIME: f64 = 4.0;
const TOP_THICKNESS_MM: f64 = 0.5;

/// ∫_a^b f(r) 2πr dr by composite 8-point Gauss–Legendre on 16 panels.
fn band_integral(f: &dyn Fn(f64) -> f64, a: f64, b: f64, gl: &[(f64, f64)]) -> f64 {
    let panels = 16;
    let h = (b - a) / panels as f64;
    let mut s = 0.0;
    for p in 0..panels {
        let c = a + h * (p as f64 + 0.5);
        for &(x, w) in gl {
            let r = c + 0.5 * h * x;
            s += w * f(r) * 2.0 * std::f64::consts::PI * r;
        }
    }
    s * 0.5 * h
}

/// Monte Carlo band integrals: (value, standard error), bins combined in quadrature.
fn mc_bands(p: &Profile) -> Vec<(f64, f64)> {
    BANDS_MM
        .iter()
        .map(|&(a, b)| {
            let i0 = (a / MC_BIN_MM).round() as usize;
            let i1 = (b / MC_BIN_MM).round() as usize;
            let mut v = 0.0;
            let mut var = 0.0;
            for i in i0..i1.min(p.value.len()) {
                v += p.value[i] * p.measure[i];
                var += (p.stderr[i] * p.measure[i]).powi(2);
            }
            (v, var.sqrt())
        })
        .collect()
}

/// Which two-layer model a comparison row shows.
#[derive(Clone, Copy, PartialEq, Eq)]
enum TwoLayerRow {
    /// Kubelka–Munk layering, index-matched interface (also the dipole rows' slot).
    Matched,
    /// The exact two-layer diffusion solution ([`TwoLayerDiffusion`]).
    Exact,
    /// Kubelka–Munk layering with every face against air.
    AirFaced,
}

struct CompareCase {
    name: String,
    channel: &'static str,
    mc: Vec<(f64, f64)>,
    models: Vec<(String, Vec<f64>)>,
}

fn compare(a: CompareArgs) -> Result<()> {
    ensure!(
        a.photons >= 1000,
        "--photons = {} must be at least 1000",
        a.photons
    );
    ensure!(
        a.thickness_mm > 0.0 && a.thickness_mm.is_finite(),
        "--thickness-mm = {} must be finite and > 0",
        Num(a.thickness_mm)
    );
    let gl = gauss_legendre(8);
    let grid = Grid::Linear {
        max_mm: BANDS_MM[BANDS_MM.len() - 1].1,
        bins: (BANDS_MM[BANDS_MM.len() - 1].1 / MC_BIN_MM).round() as usize,
    };
    let channels = ["R", "G", "B"];
    let mut cases = Vec::new();
    let t0 = std::time::Instant::now();
    let mut steps = 0u64;
    let d_top = a.thickness_mm;
    for two_layer in [false, true] {
        if a.two_layer_only && !two_layer {
            continue;
        }
        for (name, sp, sa) in SKIN {
            if two_layer && name != "Skin1" {
                continue;
            }
            for c in 0..3 {
                let sp_c = match a.bottom_sigma_s_prime_per_mm {
                    Some(s) if two_layer => s,
                    _ => sp[c],
                };
                let m = Medium::new(sa[c], sp_c, a.eta)?;
                let top = Medium::new(a.top_sigma_a_per_mm, a.top_sigma_s_prime_per_mm, a.eta)?;
                let layer = |m: &Medium, d| {
                    Layer::from_reduced(m.sigma_a_per_mm, m.sigma_s_prime_per_mm, a.g, m.eta, d)
                };
                let layers = if two_layer {
                    vec![layer(&top, Some(d_top))?, layer(&m, None)?]
                } else {
                    vec![layer(&m, None)?]
                };
                let mut cfg = McConfig::new(layers);
                cfg.photons = a.photons;
                cfg.seed = a.seed;
                cfg.radial_grid = grid;
                cfg.line_grid = grid;
                let res = mc::run(&cfg)?;
                steps += res.steps;
                let mut mcv = vec![(res.diffuse_reflectance.mean, res.diffuse_reflectance.stderr)];
                mcv.extend(mc_bands(&res.reflectance_profile));
                let mut models = Vec::new();
                // Two-layer: Kubelka–Munk with the index-matched interface (both layers n = 1.3,
                // as in the Monte Carlo), the exact two-layer diffusion solution (same
                // interface), then, for reference, Kubelka–Munk with every face against air.
                for variant in [
                    TwoLayerRow::Matched,
                    TwoLayerRow::Exact,
                    TwoLayerRow::AirFaced,
                ] {
                    if variant != TwoLayerRow::Matched && !two_layer {
                        continue;
                    }
                    for b in [Boundary::Classical, Boundary::PartialCurrent] {
                        let mut vals = Vec::new();
                        let label = if two_layer && variant == TwoLayerRow::Exact {
                            let tl = TwoLayerDiffusion::new(top, d_top, m, b)?;
                            vals.push(tl.total_reflectance());
                            for &(lo, hi) in &BANDS_MM {
                                vals.push(band_integral(&|r| tl.profile(r), lo, hi, &gl));
                            }
                            format!("two-layer-exact {}", boundary_name(b))
                        } else if two_layer {
                            let air_faces = variant == TwoLayerRow::AirFaced;
                            let tl = if air_faces {
                                let slab = Slab::new(top, d_top, b)?;
                                TwoLayer::new(slab, Dipole::new(m, b)?)?
                            } else {
                                TwoLayer::index_matched(top, d_top, m, b)?
                            };
                            vals.push(tl.total_reflectance());
                            for &(lo, hi) in &BANDS_MM {
                                vals.push(band_integral(&|r| tl.profile(r), lo, hi, &gl));
                            }
                            if air_faces {
                                format!("two-layer {} (air-faced interface)", boundary_name(b))
                            } else {
                                format!("two-layer {}", boundary_name(b))
                            }
                        } else {
                            let d = Dipole::new(m, b)?;
                            vals.push(d.total_reflectance());
                            for &(lo, hi) in &BANDS_MM {
                                vals.push(band_integral(&|r| d.reflectance_r(r), lo, hi, &gl));
                            }
                            format!("dipole {}", boundary_name(b))
                        };
                        models.push((label, vals));
                    }
                }
                cases.push(CompareCase {
                    name: if two_layer {
                        format!("epi/{name}")
                    } else {
                        name.to_string()
                    },
                    channel: channels[c],
                    mc: mcv,
                    models,
                });
            }
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let mut o = String::new();

    let mut header = vec![
        "case".to_string(),
        "ch".into(),
        "row".into(),
        "total".into(),
    ];
    header.extend(BANDS_MM.iter().map(|(lo, hi)| format!("{lo}–{hi} mm")));
    let mut rows = vec![header];
    for c in &cases {
        let mut r = vec![c.name.clone(), c.channel.into(), "MC R ± SE".into()];
        r.extend(c.mc.iter().map(|(v, se)| format!("{v:.4} ±{se:.4}")));
        rows.push(r);
        for (label, vals) in &c.models {
            let mut r = vec![c.name.clone(), c.channel.into(), label.clone()];
            r.extend(vals.iter().zip(&c.mc).map(|(m, (v, se))| {
                format!("{:+.1}% ±{:.1}", 100.0 * (m - v) / v, 100.0 * se / v)
            }));
            rows.push(r);
        }
    }
    writeln!(
 o,
        "# skinrig model compare: diffusion vs Monte Carlo, η = {} (every layer, under air), MC g = {} with σ's fixed (σs = σ's/(1 − g)), {} photons per case, seed {}",
        a.eta, a.g, a.photons, a.seed
    )?;
    writeln!(
 o,
        "# model rows: (model − MC)/MC of the reflectance integrated over the band (total: R), ± the MC standard error relative to MC, in %"
    )?;
    writeln!(
 o,
        "# epi/Skin1: a {} mm epidermis-like top layer (σa = {}, σ's = {} /mm, all channels; {:.2} transport mean free paths thick) over Skin1{}",
        d_top,
        a.top_sigma_a_per_mm,
        a.top_sigma_s_prime_per_mm,
        d_top * (a.top_sigma_a_per_mm + a.top_sigma_s_prime_per_mm),
        match a.bottom_sigma_s_prime_per_mm {
            Some(s) => format!(" with σ's = {s} /mm in every channel"),
            None => String::new(),
        }
    )?;
    writeln!(
        o,
        "# MC: {} runs, {:.1} s, {:.2e} steps",
        cases.len(),
        secs,
        steps as f64
    )?;
    print_table(&mut o, &rows, a.markdown)?;
    emit(&o)
}

/// Writes `text` to stdout; a closed pipe (`| head`) ends the output quietly instead of
/// panicking.
pub fn emit(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("cannot write to stdout"),
    }
}

/// Prints `rows` (the first is the header) aligned, or as a Markdown table.
pub fn print_table(o: &mut String, rows: &[Vec<String>], markdown: bool) -> std::fmt::Result {
    if markdown {
        for (i, r) in rows.iter().enumerate() {
            // A `|` inside a cell (|Δα'|) would end the cell.
            let cells: Vec<String> = r.iter().map(|c| c.replace('|', "\\|")).collect();
            writeln!(o, "| {} |", cells.join(" | "))?;
            if i == 0 {
                writeln!(o, "|{}", "---|".repeat(r.len()))?;
            }
        }
        return Ok(());
    }
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    for r in rows {
        let line: Vec<String> = r
            .iter()
            .zip(&widths)
            .map(|(s, &w)| format!("{s}{}", " ".repeat(w - s.chars().count())))
            .collect();
        writeln!(o, "{}", line.join("  ").trim_end())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse_and_reject() {
        let r = parse_range("0:1:0.25").unwrap();
        assert_eq!(r.points, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(parse_range("0.1:0.3:0.1").unwrap().points.len(), 3);
        assert!(parse_range("1:0:0.1").unwrap_err().contains("inverted"));
        assert!(parse_range("0:1").is_err());
        assert!(parse_range("0:1:0").unwrap_err().contains("STEP"));
        assert!(parse_range("a:1:0.1").unwrap_err().contains("START"));
    }

    #[test]
    fn mc_windows_are_centred_when_start_is_a_half_step_multiple() {
        let r = parse_range("0:2:0.5").unwrap();
        let (g, w) = mc_windows(&r).unwrap();
        assert_eq!(g.bins(), 9);
        assert_eq!(w[0], (0, 1));
        assert_eq!(w[1], (1, 3));
        assert_eq!(w[4], (7, 9));
    }
}
