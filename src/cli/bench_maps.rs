//! `skinrig bench maps`: per-pixel maps throughput (table build timed apart) and the maximum
//! error of every output plane against direct root finding on a random sample of valid pixels.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use clap::Args;
use rayon::prelude::*;
use skinrig::fit::maps::{
    compute_maps, compute_maps_into, exact_pixel, Interface, MapInput, MapSet, MapTables,
    PixelStatus, Plane, RegionIds, RegionParams, DEFAULT_TABLE_TOLERANCE,
};
use skinrig::model::dipole::dipole_total_reflectance;
use skinrig::model::{Boundary, Medium, Slab, TwoLayer};

use super::model::{emit, print_table};

#[derive(Debug, Args)]
pub struct BenchMapsArgs {
    /// Image side in pixels (size × size pixels of one channel).
    #[arg(long, default_value_t = 2048)]
    pub size: usize,
    /// Timed repetitions (the best is reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Valid pixels checked against direct root finding (at least 10 000).
    #[arg(long, default_value_t = 20_000)]
    pub samples: usize,
    /// Tolerance of the tabulated inversions.
    #[arg(long, default_value_t = DEFAULT_TABLE_TOLERANCE)]
    pub tolerance: f64,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
}

/// The bench's regions: the left half an epidermis-like slab on an index-matched dermis
/// (partial-current), the right half the notes' seed form (faces in air, classical).
fn regions() -> [RegionParams; 2] {
    [
        RegionParams {
            sigma_t_prime1_per_mm: 3.0,
            thickness_mm: 0.1,
            sigma_t_prime2_per_mm: 1.5,
            eta: 1.4,
            interface: Interface::IndexMatched { eta2: 1.4 },
            boundary: Boundary::PartialCurrent,
        },
        RegionParams {
            sigma_t_prime1_per_mm: 4.3,
            thickness_mm: 0.05,
            sigma_t_prime2_per_mm: 1.2,
            eta: 1.4,
            interface: Interface::AirFaces,
            boundary: Boundary::Classical,
        },
    ]
}

fn xorshift(s: &mut u64) -> f64 {
    *s ^= *s << 13;
    *s ^= *s >> 7;
    *s ^= *s << 17;
    (*s >> 11) as f64 / (1u64 << 53) as f64
}

struct Synthetic {
    r_direct: Vec<f32>,
    r_indirect: Vec<f32>,
    skip: Vec<bool>,
    region: Vec<u8>,
}

/// R_direct, R_indirect of the forward model at (α'1, α'2) for a region: the two-layer model
/// ([`TwoLayer::index_matched`]) or the notes' seed form with faces in air.
fn forward_totals(p: &RegionParams, a1: f64, a2: f64) -> Result<(f64, f64)> {
    let top = Medium::from_albedo(a1, p.sigma_t_prime1_per_mm, p.eta)?;
    Ok(match p.interface {
        Interface::IndexMatched { eta2 } => {
            let bottom = Medium::from_albedo(a2, p.sigma_t_prime2_per_mm, eta2)?;
            let two = TwoLayer::index_matched(top, p.thickness_mm, bottom, p.boundary)?;
            (two.direct_reflectance(), two.indirect_reflectance())
        }
        Interface::AirFaces => {
            let slab = Slab::new(top, p.thickness_mm, p.boundary)?;
            let top = slab.diffusion();
            let (r1, t1) = (top.total_reflectance(), top.total_transmittance());
            let r2 = dipole_total_reflectance(a2, p.eta, p.boundary)?;
            (r1, t1 * t1 * r2 / (1.0 - r1 * r2))
        }
    })
}

/// Skin-like maps: smooth α'1 ∈ [0.6, 0.99] and α'2 ∈ [0.9, 0.9995] fields pushed through the
/// forward model of each region (tabulated on a 64 × 64 grid, bilinear), plus 2% noise (some
/// pixels then fall outside the attainable range), 0.5% of pixels with 3× the indirect light
/// (mostly KM-invalid), a masked border (background) and saturated spots, a few NaN pixels; two regions (left/right halves).
fn synthetic(size: usize, params: &[RegionParams]) -> Result<Synthetic> {
    const G: usize = 64;
    let (a1_lo, a1_hi, a2_lo, a2_hi) = (0.6, 0.99, 0.9, 0.9995);
    let mut grids = Vec::new();
    for p in params {
        let mut g = vec![(0.0, 0.0); G * G];
        for i in 0..G {
            for j in 0..G {
                let a1 = a1_lo + (a1_hi - a1_lo) * i as f64 / (G - 1) as f64;
                let a2 = a2_lo + (a2_hi - a2_lo) * j as f64 / (G - 1) as f64;
                g[i * G + j] = forward_totals(p, a1, a2)?;
            }
        }
        grids.push(g);
    }
    let n = size * size;
    let mut r_direct = vec![0f32; n];
    let mut r_indirect = vec![0f32; n];
    let mut skip = vec![false; n];
    let region: Vec<u8> = (0..n).map(|i| u8::from(i % size >= size / 2)).collect();
    r_direct
        .par_chunks_mut(size)
        .zip(r_indirect.par_chunks_mut(size))
        .zip(skip.par_chunks_mut(size))
        .enumerate()
        .for_each(|(y, ((rd, ri), sk))| {
            let mut s = 0x9E37_79B9_7F4A_7C15u64 ^ (y as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
            let fy = y as f64 / size as f64;
            for x in 0..size {
                let fx = x as f64 / size as f64;
                let g = &grids[usize::from(x >= size / 2)];
                let u = 0.5 + 0.5 * (6.0 * fx + 2.0 * fy).sin() * (4.0 * fy).cos();
                let v = 0.5 + 0.5 * (5.0 * fy - 3.0 * fx).sin();
                let (gi, gj) = (u * (G - 1) as f64, v * (G - 1) as f64);
                let (i, j) = ((gi as usize).min(G - 2), (gj as usize).min(G - 2));
                let (ti, tj) = (gi - i as f64, gj - j as f64);
                let lerp = |k: usize| -> f64 {
                    let at = |a: usize, b: usize| {
                        if k == 0 {
                            g[a * G + b].0
                        } else {
                            g[a * G + b].1
                        }
                    };
                    (1.0 - ti) * ((1.0 - tj) * at(i, j) + tj * at(i, j + 1))
                        + ti * ((1.0 - tj) * at(i + 1, j) + tj * at(i + 1, j + 1))
                };
                let noise = |s: &mut u64| 1.0 + 0.04 * (xorshift(s) - 0.5);
                rd[x] = (lerp(0) * noise(&mut s)) as f32;
                ri[x] = (lerp(1) * noise(&mut s)) as f32;
                let r = ((fx - 0.5).powi(2) + (fy - 0.5).powi(2)).sqrt();
                let spot = ((fx * 16.0).fract() - 0.5).hypot((fy * 16.0).fract() - 0.5) < 0.05;
                sk[x] = r > 0.48 || spot;
                let glitch = xorshift(&mut s);
                if glitch < 1e-4 {
                    rd[x] = f32::NAN;
                } else if glitch < 5e-3 {
                    // Specular glints and separation artefacts: too much indirect light.
                    ri[x] *= 3.0;
                }
            }
        });
    Ok(Synthetic {
        r_direct,
        r_indirect,
        skip,
        region,
    })
}

/// Per plane: max |f32 plane − exact| and max |f64 table − exact| over the sample; and the
/// sampled pixels whose status differs from the exact one.
struct ErrorReport {
    checked: usize,
    plane_error: [f64; Plane::COUNT],
    table_error: [f64; Plane::COUNT],
    status_mismatch: usize,
}

fn check_errors(
    data: &Synthetic,
    maps: &MapSet,
    tables: &MapTables,
    params: &[RegionParams],
    samples: usize,
) -> ErrorReport {
    // Random distinct-enough pixels among those not masked: the sample's valid ones are checked.
    let n = maps.status().len();
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let mut picks = Vec::new();
    let want_valid = samples;
    let mut valid = 0;
    let mut tries = 0;
    while valid < want_valid && tries < 50 * samples {
        tries += 1;
        let i = ((xorshift(&mut s) * n as f64) as usize).min(n - 1);
        if data.skip[i] {
            continue;
        }
        if maps.status()[i] == PixelStatus::Valid as u8 {
            valid += 1;
        }
        picks.push(i);
    }
    let per: Vec<([f64; Plane::COUNT], [f64; Plane::COUNT], bool, bool)> = picks
        .par_iter()
        .map(|&i| {
            let p = &params[usize::from(data.region[i])];
            let (rd, ri) = (f64::from(data.r_direct[i]), f64::from(data.r_indirect[i]));
            let exact = exact_pixel(p, rd, ri);
            let got = maps.status()[i];
            let mut pe = [0.0; Plane::COUNT];
            let mut te = [0.0; Plane::COUNT];
            let (mismatch, checked) = match exact {
                Ok(v) => {
                    if got != PixelStatus::Valid as u8 {
                        (true, false)
                    } else {
                        let t = tables.regions()[usize::from(data.region[i])].pixel(rd, ri);
                        for plane in Plane::ALL {
                            let e = v.get(plane);
                            pe[plane as usize] = (f64::from(maps.plane(plane)[i]) - e).abs();
                            te[plane as usize] = match t {
                                Ok(t) => (t.get(plane) - e).abs(),
                                Err(_) => f64::INFINITY,
                            };
                        }
                        (false, true)
                    }
                }
                Err(st) => (st as u8 != got, false),
            };
            (pe, te, mismatch, checked)
        })
        .collect();
    let mut r = ErrorReport {
        checked: 0,
        plane_error: [0.0; Plane::COUNT],
        table_error: [0.0; Plane::COUNT],
        status_mismatch: 0,
    };
    for (pe, te, mismatch, checked) in per {
        r.status_mismatch += usize::from(mismatch);
        r.checked += usize::from(checked);
        for k in 0..Plane::COUNT {
            r.plane_error[k] = r.plane_error[k].max(pe[k]);
            r.table_error[k] = r.table_error[k].max(te[k]);
        }
    }
    r
}

/// Best wall time of `reps` runs into one reused [`MapSet`] (the first run allocates it, so
/// the best is the steady state of a stream of frames).
fn time_maps(
    input: &MapInput<'_>,
    tables: &MapTables,
    reps: usize,
    threads: usize,
) -> Result<(f64, MapSet)> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot build the rayon pool")?;
    pool.install(|| {
        let mut maps = compute_maps(input, tables)?;
        let mut best = f64::INFINITY;
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            compute_maps_into(input, tables, &mut maps)?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        Ok((best, maps))
    })
}

pub fn run(a: BenchMapsArgs) -> Result<()> {
    ensure!(a.size >= 16, "--size = {} must be at least 16", a.size);
    ensure!(
        a.samples >= 10_000,
        "--samples = {} must be at least 10000",
        a.samples
    );
    let params = regions();
    let data = synthetic(a.size, &params)?;
    let t0 = Instant::now();
    let tables = MapTables::new(&params, a.tolerance)?;
    let build_s = t0.elapsed().as_secs_f64();
    let input = MapInput {
        width: a.size,
        height: a.size,
        r_direct: &data.r_direct,
        r_indirect: &data.r_indirect,
        skip: Some(&data.skip),
        regions: RegionIds::U8(&data.region),
    };
    let all = rayon::current_num_threads();
    // The machine may be shared: the load says how much of it the timings had.
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|l| l.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".into());
    let mut runs = Vec::new();
    for th in if all > 1 { vec![1, all] } else { vec![1] } {
        runs.push((th, time_maps(&input, &tables, a.reps, th)?));
    }
    let maps = &runs[runs.len() - 1].1 .1;
    let err = check_errors(&data, maps, &tables, &params, a.samples);
    let px = (a.size * a.size) as f64;

    let mut o = String::new();
    writeln!(
        o,
        "# skinrig bench maps: {0}×{0} pixels of one channel, 2 regions (left: σ't1 3.0 /mm, \
         d 0.1 mm, σ't2 1.5 /mm, η 1.4 index-matched, partial-current; right: σ't1 4.3 /mm, \
         d 0.05 mm, σ't2 1.2 /mm, η 1.4 faces in air, classical), best of {1}",
        a.size, a.reps
    )?;
    writeln!(
        o,
        "# table build (2 regions × slab + dipole, tolerance {:.0e}, in parallel): {:.1} ms",
        a.tolerance,
        build_s * 1e3
    )?;
    for (i, r) in tables.regions().iter().enumerate() {
        let (s, d) = r.measured_error();
        writeln!(
            o,
            "#   region {i}: slab {} intervals (max midpoint error {:.1e}), dipole {} intervals \
             ({:.1e})",
            s.intervals,
            s.worst(),
            d.intervals,
            d.worst()
        )?;
    }
    writeln!(
        o,
        "# {} hardware threads in the rayon pool; 1-minute load average before the timings: {load}",
        all
    )?;
    let mut t = vec![vec![
        "threads".to_string(),
        "best s".into(),
        "Mpixel/s (per channel)".into(),
        "RGB Mpixel/s".into(),
        "ns/pixel/thread".into(),
    ]];
    for (th, (secs, _)) in &runs {
        t.push(vec![
            th.to_string(),
            format!("{secs:.4}"),
            format!("{:.1}", px / secs / 1e6),
            format!("{:.1}", px / secs / 3e6),
            format!("{:.1}", secs * 1e9 * *th as f64 / px),
        ]);
    }
    print_table(&mut o, &t, a.markdown)?;
    writeln!(o)?;
    let mut t = vec![vec!["status".to_string(), "pixels".into(), "share".into()]];
    for (s, c) in maps.counts() {
        t.push(vec![
            s.name().to_string(),
            c.to_string(),
            format!("{:.1}%", 100.0 * c as f64 / px),
        ]);
    }
    print_table(&mut o, &t, a.markdown)?;
    writeln!(o)?;
    writeln!(
        o,
        "# max |error| against direct root finding (Brent: slab_faces_from_reflectance, \
         dipole_albedo) on {} random valid pixels; {} sampled pixels with a different status",
        err.checked, err.status_mismatch
    )?;
    let mut t = vec![vec![
        "plane".to_string(),
        "f32 plane".into(),
        "f64 tables".into(),
        "≤ 1e-6".into(),
    ]];
    for plane in Plane::ALL {
        let k = plane as usize;
        t.push(vec![
            plane.name().to_string(),
            format!("{:.2e}", err.plane_error[k]),
            format!("{:.2e}", err.table_error[k]),
            if err.plane_error[k] <= 1e-6 {
                "yes"
            } else {
                "NO"
            }
            .into(),
        ]);
    }
    print_table(&mut o, &t, a.markdown)?;
    writeln!(
        o,
        "# f32 plane = stored value (includes f32 rounding, ≤ 6e-8 relative); f64 tables = the \
         same pixel through the tables in f64"
    )?;
    emit(&o)
}
