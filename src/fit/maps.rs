//! Per-pixel maps (`docs/fit.md`, "Per-pixel maps"): from the separated R_direct and R_indirect
//! images of one colour channel and the per-region fitted length scales, the seed method's
//! quantities for every pixel:
//!
//! 1. R1 = R_direct;
//! 2. α'1 from the slab inverse at the region's (σ't1, d), and at that α'1 the slab's T1 (and,
//!    for an index-matched interface, T1' and R1' seen from below);
//! 3. R2 = R_indirect / (T1·T1' + R1'·R_indirect) (the notes' R_indirect / (T1² + R1·R_indirect)
//!    for faces in air), invalid where R_indirect·(1 − R1') > T1·T1' (R2 would exceed 1);
//! 4. α'2 from the dipole inverse of R2;
//! 5. σ's = α'·σ't and σa = (1 − α')·σ't for both layers.
//!
//! Inversions are tabulated ([`SlabMapTable`], [`DipoleMapTable`]: knots uniform in R, cubic
//! Hermite, no Newton step, error measured against exact root finding at build time); the pixel
//! loop runs on rayon over chunks of rows. Output planes are f32; the math is f64. An invalid
//! pixel gets 0 in every plane and a [`PixelStatus`] saying why: no NaN ever leaves this module.
//! [`exact_pixel`] is the same computation by direct root finding, the reference for tests and
//! `skinrig bench maps`.

use rayon::prelude::*;

use super::FitError;
use crate::model::inverse::{dipole_albedo, slab_faces_from_reflectance};
use crate::model::inverse::{DipoleMapTable, SlabMapTable, UniformTableCheck};
use crate::model::{Boundary, InputError, ModelError};

/// Default tolerance of the tabulated inversions (every tabulated output, absolute), well below
/// the maps' 1e-6 target so that the f32 rounding of the planes dominates.
pub const DEFAULT_TABLE_TOLERANCE: f64 = 1e-9;

/// How the two layers meet, which decides the slab's bottom face and the dipole's boundary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Interface {
    /// As [`crate::model::TwoLayer::index_matched`], the forward model the refinement fits:
    /// layer 2 has index `eta2` against air; the slab's bottom face sees η/η2, the dipole's top
    /// face η2/η (both 1 for equal indices); R2 = R_ind/(T1·T1' + R1'·R_ind).
    IndexMatched {
        /// Layer 2's refractive index relative to air.
        eta2: f64,
    },
    /// The seed method as written in the notes: every face of both models sees air at η, the
    /// slab looks the same from both sides, R2 = R_ind/(T1² + R1·R_ind).
    AirFaces,
}

/// The fitted length scales of one region for one channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionParams {
    /// Layer 1 reduced extinction σ't1 (1/mm), > 0.
    pub sigma_t_prime1_per_mm: f64,
    /// Layer 1 (slab) thickness d (mm), finite, > 0.
    pub thickness_mm: f64,
    /// Layer 2 reduced extinction σ't2 (1/mm), > 0.
    pub sigma_t_prime2_per_mm: f64,
    /// Layer 1 refractive index relative to air.
    pub eta: f64,
    /// How the layers meet.
    pub interface: Interface,
    /// Boundary model of both diffusion models.
    pub boundary: Boundary,
}

impl RegionParams {
    /// (slab bottom-face η, dipole η) for this interface.
    fn face_etas(&self) -> (f64, f64) {
        match self.interface {
            Interface::IndexMatched { eta2 } => (self.eta / eta2, eta2 / self.eta),
            Interface::AirFaces => (self.eta, self.eta),
        }
    }

    fn validate(&self, region: usize) -> Result<(), FitError> {
        let bad = |name: &'static str, value: f64, why: &'static str| {
            Err(FitError::BadRegion {
                region,
                name,
                value,
                why,
            })
        };
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.sigma_t_prime1_per_mm) {
            return bad(
                "sigma_t_prime1_per_mm",
                self.sigma_t_prime1_per_mm,
                "must be finite and > 0",
            );
        }
        if !positive(self.thickness_mm) {
            return bad("thickness_mm", self.thickness_mm, "must be finite and > 0");
        }
        if !positive(self.sigma_t_prime2_per_mm) {
            return bad(
                "sigma_t_prime2_per_mm",
                self.sigma_t_prime2_per_mm,
                "must be finite and > 0",
            );
        }
        if !positive(self.eta) {
            return bad("eta", self.eta, "must be finite and > 0");
        }
        if let Interface::IndexMatched { eta2 } = self.interface {
            if !positive(eta2) {
                return bad("eta2", eta2, "must be finite and > 0");
            }
        }
        Ok(())
    }
}

/// The tabulated inversions of one region (one channel).
#[derive(Debug, Clone)]
pub struct RegionTables {
    params: RegionParams,
    slab: SlabMapTable,
    dipole: DipoleMapTable,
}

impl RegionTables {
    /// Builds both tables for `params` to `tolerance`; `region` names it in errors.
    pub fn new(params: RegionParams, region: usize, tolerance: f64) -> Result<Self, FitError> {
        params.validate(region)?;
        let (bottom_eta, dipole_eta) = params.face_etas();
        let slab = SlabMapTable::new(
            params.sigma_t_prime1_per_mm,
            params.thickness_mm,
            params.eta,
            bottom_eta,
            params.boundary,
            tolerance,
        )?;
        let dipole = DipoleMapTable::new(dipole_eta, params.boundary, tolerance)?;
        Ok(RegionTables {
            params,
            slab,
            dipole,
        })
    }

    /// The region's parameters.
    pub fn params(&self) -> &RegionParams {
        &self.params
    }

    /// Measured errors of the slab and the dipole table.
    pub fn measured_error(&self) -> (&UniformTableCheck, &UniformTableCheck) {
        (self.slab.measured_error(), self.dipole.measured_error())
    }

    /// One pixel by the tables (f64; the maps store it as f32).
    #[inline]
    pub fn pixel(&self, r_direct: f64, r_indirect: f64) -> Result<PixelValues, PixelStatus> {
        if !(r_direct.is_finite() && r_indirect.is_finite()) {
            return Err(PixelStatus::NonFinite);
        }
        let Some(s) = self.slab.lookup(r_direct) else {
            return Err(match self.slab.ambiguous_range() {
                Some((lo, hi)) if r_direct > lo && r_direct <= hi => PixelStatus::DirectAmbiguous,
                _ => PixelStatus::DirectOutOfRange,
            });
        };
        if !(0.0..=1.0).contains(&r_indirect) {
            return Err(PixelStatus::IndirectOutOfRange);
        }
        let r2 = layer2_reflectance(
            r_indirect,
            s.transmittance_product,
            s.reflectance_from_below,
        )?;
        let albedo2 = self.dipole.lookup(r2).ok_or(PixelStatus::KmInvalid)?;
        Ok(PixelValues::new(
            &self.params,
            r_direct,
            s.transmittance,
            r2,
            s.albedo,
            albedo2,
        ))
    }
}

/// R2 = R_ind/(T1T1' + R1'R_ind), or [`PixelStatus::KmInvalid`] where R_ind(1 − R1') > T1T1'
/// (R2 > 1) or the denominator vanishes (T1 = 0 and R_ind = 0: R2 undetermined).
#[inline]
fn layer2_reflectance(r_ind: f64, tt: f64, r_below: f64) -> Result<f64, PixelStatus> {
    let den = tt + r_below * r_ind;
    if r_ind * (1.0 - r_below) > tt || den <= 0.0 {
        return Err(PixelStatus::KmInvalid);
    }
    Ok((r_ind / den).min(1.0))
}

/// One pixel by direct root finding ([`slab_faces_from_reflectance`], [`dipole_albedo`]): the
/// reference for the tables. Same statuses as [`RegionTables::pixel`], except that an input the
/// exact inverses reject for another reason is reported as out of range.
pub fn exact_pixel(
    params: &RegionParams,
    r_direct: f64,
    r_indirect: f64,
) -> Result<PixelValues, PixelStatus> {
    if !(r_direct.is_finite() && r_indirect.is_finite()) {
        return Err(PixelStatus::NonFinite);
    }
    let (bottom_eta, dipole_eta) = params.face_etas();
    let slab = slab_faces_from_reflectance(
        r_direct,
        params.sigma_t_prime1_per_mm,
        params.thickness_mm,
        params.eta,
        bottom_eta,
        params.boundary,
    )
    .map_err(|e| match e {
        ModelError::Input(InputError::Ambiguous { .. }) => PixelStatus::DirectAmbiguous,
        _ => PixelStatus::DirectOutOfRange,
    })?;
    if !(0.0..=1.0).contains(&r_indirect) {
        return Err(PixelStatus::IndirectOutOfRange);
    }
    let t = slab.totals;
    let r2 = layer2_reflectance(
        r_indirect,
        t.transmittance * t.transmittance_from_below,
        t.reflectance_from_below,
    )?;
    let albedo2 =
        dipole_albedo(r2, dipole_eta, params.boundary).map_err(|_| PixelStatus::KmInvalid)?;
    Ok(PixelValues::new(
        params,
        r_direct,
        t.transmittance,
        r2,
        slab.albedo,
        albedo2,
    ))
}

/// Every output of one valid pixel, f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelValues {
    /// The output planes' values, indexed by [`Plane`] (`values[Plane::T1 as usize]`).
    pub values: [f64; Plane::COUNT],
}

impl PixelValues {
    fn new(p: &RegionParams, r1: f64, t1: f64, r2: f64, albedo1: f64, albedo2: f64) -> Self {
        let (st1, st2) = (p.sigma_t_prime1_per_mm, p.sigma_t_prime2_per_mm);
        PixelValues {
            values: [
                r1,
                t1,
                r2,
                albedo1,
                albedo2,
                (1.0 - albedo1) * st1,
                albedo1 * st1,
                (1.0 - albedo2) * st2,
                albedo2 * st2,
            ],
        }
    }

    /// The value of one plane.
    pub fn get(&self, plane: Plane) -> f64 {
        self.values[plane as usize]
    }
}

/// The output planes of a [`MapSet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Plane {
    /// R1 = R_direct (dimensionless).
    R1,
    /// Layer 1 total transmittance T1 (from above, dimensionless).
    T1,
    /// Layer 2 total reflectance R2 (dimensionless).
    R2,
    /// Layer 1 reduced albedo α'1.
    Albedo1,
    /// Layer 2 reduced albedo α'2.
    Albedo2,
    /// Layer 1 absorption σa1 (1/mm).
    SigmaA1PerMm,
    /// Layer 1 reduced scattering σ's1 (1/mm).
    SigmaSPrime1PerMm,
    /// Layer 2 absorption σa2 (1/mm).
    SigmaA2PerMm,
    /// Layer 2 reduced scattering σ's2 (1/mm).
    SigmaSPrime2PerMm,
}

impl Plane {
    /// Number of planes.
    pub const COUNT: usize = 9;
    /// Every plane, in storage order.
    pub const ALL: [Plane; Plane::COUNT] = [
        Plane::R1,
        Plane::T1,
        Plane::R2,
        Plane::Albedo1,
        Plane::Albedo2,
        Plane::SigmaA1PerMm,
        Plane::SigmaSPrime1PerMm,
        Plane::SigmaA2PerMm,
        Plane::SigmaSPrime2PerMm,
    ];

    /// The plane's name in files (EXR channel suffix), units in the name.
    pub fn name(self) -> &'static str {
        match self {
            Plane::R1 => "r1",
            Plane::T1 => "t1",
            Plane::R2 => "r2",
            Plane::Albedo1 => "albedo1",
            Plane::Albedo2 => "albedo2",
            Plane::SigmaA1PerMm => "sigma_a1_per_mm",
            Plane::SigmaSPrime1PerMm => "sigma_s_prime1_per_mm",
            Plane::SigmaA2PerMm => "sigma_a2_per_mm",
            Plane::SigmaSPrime2PerMm => "sigma_s_prime2_per_mm",
        }
    }
}

/// Why a pixel has (or lacks) values. Stored as its `u8` code in [`MapSet::status`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum PixelStatus {
    /// Every plane holds a value.
    Valid = 0,
    /// Skipped by the caller's mask (background, saturated, …).
    Masked = 1,
    /// The pixel's region id has no parameters.
    NoRegion = 2,
    /// R_direct or R_indirect is NaN or infinite.
    NonFinite = 3,
    /// R_direct is outside [0, R1(α'1 = 1)] for the region's slab.
    DirectOutOfRange = 4,
    /// R_direct is reached by two layer-1 albedos: the slab's R1(α') is not monotone (see
    /// [`SlabMapTable::ambiguous_range`]) and R_direct lies in (R1(α'1 = 1), peak].
    DirectAmbiguous = 5,
    /// R_indirect is outside [0, 1].
    IndirectOutOfRange = 6,
    /// Kubelka–Munk invalid: R_indirect·(1 − R1') > T1·T1' (R2 would exceed 1, or the dipole's
    /// maximum), or T1 = 0 (R2 undetermined).
    KmInvalid = 7,
}

impl PixelStatus {
    /// Number of statuses.
    pub const COUNT: usize = 8;
    /// Every status, by code.
    pub const ALL: [PixelStatus; PixelStatus::COUNT] = [
        PixelStatus::Valid,
        PixelStatus::Masked,
        PixelStatus::NoRegion,
        PixelStatus::NonFinite,
        PixelStatus::DirectOutOfRange,
        PixelStatus::DirectAmbiguous,
        PixelStatus::IndirectOutOfRange,
        PixelStatus::KmInvalid,
    ];

    /// The status of a stored code (`None` for a code no status has).
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(usize::from(code)).copied()
    }

    /// The status's name in files (`reason_counts` JSON keys).
    pub fn name(self) -> &'static str {
        match self {
            PixelStatus::Valid => "valid",
            PixelStatus::Masked => "masked",
            PixelStatus::NoRegion => "no_region",
            PixelStatus::NonFinite => "non_finite",
            PixelStatus::DirectOutOfRange => "r_direct_out_of_range",
            PixelStatus::DirectAmbiguous => "r_direct_ambiguous",
            PixelStatus::IndirectOutOfRange => "r_indirect_out_of_range",
            PixelStatus::KmInvalid => "km_invalid",
        }
    }
}

/// The region of every pixel.
#[derive(Debug, Clone, Copy)]
pub enum RegionIds<'a> {
    /// One region (index 0) everywhere.
    Single,
    /// One `u8` region index per pixel.
    U8(&'a [u8]),
    /// One `u16` region index per pixel.
    U16(&'a [u16]),
}

/// One channel's inputs, row-major planes of `width × height`.
#[derive(Debug, Clone, Copy)]
pub struct MapInput<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Per-pixel R_direct (reflectance, dimensionless).
    pub r_direct: &'a [f32],
    /// Per-pixel R_indirect (reflectance, dimensionless).
    pub r_indirect: &'a [f32],
    /// Pixels to skip (`true` = skip: background, saturated), or `None` for none.
    pub skip: Option<&'a [bool]>,
    /// Region of every pixel, an index into [`MapTables`]' regions.
    pub regions: RegionIds<'a>,
}

/// Tables of every region for one channel.
#[derive(Debug, Clone)]
pub struct MapTables {
    regions: Vec<RegionTables>,
}

impl MapTables {
    /// Builds the tables of every region (in parallel) to `tolerance`
    /// ([`DEFAULT_TABLE_TOLERANCE`] is the maps' default).
    pub fn new(regions: &[RegionParams], tolerance: f64) -> Result<Self, FitError> {
        if regions.is_empty() {
            return Err(FitError::BadParameter {
                name: "regions",
                value: 0.0,
                why: "need the parameters of at least one region",
            });
        }
        let regions = regions
            .par_iter()
            .enumerate()
            .map(|(i, p)| RegionTables::new(*p, i, tolerance))
            .collect::<Result<Vec<_>, _>>()?;
        for (i, r) in regions.iter().enumerate() {
            let (slab, dipole) = r.measured_error();
            if !(slab.met() && dipole.met()) {
                tracing::warn!(
                    region = i,
                    "the map tables reach {:.1e} (slab) and {:.1e} (dipole), not the asked \
                     {tolerance:.0e}, at their knot cap: this region's maps are good to that",
                    slab.worst(),
                    dipole.worst()
                );
            }
        }
        Ok(MapTables { regions })
    }

    /// The tables of every region, by region index.
    pub fn regions(&self) -> &[RegionTables] {
        &self.regions
    }
}

/// The maps of one channel: f32 planes (see [`Plane`] for names and units), a status code per
/// pixel and the count of each status.
#[derive(Debug, Clone, PartialEq)]
pub struct MapSet {
    width: usize,
    height: usize,
    planes: [Vec<f32>; Plane::COUNT],
    status: Vec<u8>,
    counts: [u64; PixelStatus::COUNT],
}

impl MapSet {
    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// One plane, row-major; 0 where the pixel is not valid.
    pub fn plane(&self, plane: Plane) -> &[f32] {
        &self.planes[plane as usize]
    }

    /// The [`PixelStatus`] code of every pixel, row-major.
    pub fn status(&self) -> &[u8] {
        &self.status
    }

    /// How many pixels have `status`.
    pub fn count(&self, status: PixelStatus) -> u64 {
        self.counts[status as usize]
    }

    /// (status, count) for every status, by code.
    pub fn counts(&self) -> Vec<(PixelStatus, u64)> {
        PixelStatus::ALL
            .iter()
            .map(|&s| (s, self.counts[s as usize]))
            .collect()
    }
}

/// Pixels per parallel job (whole rows): enough to amortise scheduling, small enough to balance.
const JOB_PIXELS: usize = 1 << 15;

/// Computes the maps of one channel. Fails only on inconsistent inputs (plane sizes); every
/// per-pixel problem is a [`PixelStatus`].
pub fn compute_maps(input: &MapInput<'_>, tables: &MapTables) -> Result<MapSet, FitError> {
    let mut out = MapSet {
        width: 0,
        height: 0,
        planes: std::array::from_fn(|_| Vec::new()),
        status: Vec::new(),
        counts: [0; PixelStatus::COUNT],
    };
    compute_maps_into(input, tables, &mut out)?;
    Ok(out)
}

/// [`compute_maps`] into an existing [`MapSet`], reusing its buffers (no allocation, and no
/// first-touch page faults, when the size is unchanged: the case of a stream of frames).
pub fn compute_maps_into(
    input: &MapInput<'_>,
    tables: &MapTables,
    out: &mut MapSet,
) -> Result<(), FitError> {
    let n = input
        .width
        .checked_mul(input.height)
        .ok_or(FitError::BadParameter {
            name: "width * height",
            value: input.width as f64 * input.height as f64,
            why: "overflows the address space",
        })?;
    let check = |name: &'static str, len: usize| {
        if len != n {
            return Err(FitError::PlaneSize {
                name,
                len,
                width: input.width,
                height: input.height,
            });
        }
        Ok(())
    };
    check("r_direct", input.r_direct.len())?;
    check("r_indirect", input.r_indirect.len())?;
    if let Some(m) = input.skip {
        check("skip", m.len())?;
    }
    match input.regions {
        RegionIds::Single => {}
        RegionIds::U8(r) => check("regions", r.len())?,
        RegionIds::U16(r) => check("regions", r.len())?,
    }

    // Every sample is written below, so the old contents need no clearing.
    for p in out.planes.iter_mut() {
        p.resize(n, 0.0);
    }
    out.status.resize(n, 0);
    out.width = input.width;
    out.height = input.height;
    let rows = (JOB_PIXELS / input.width.max(1)).max(1);
    let chunk = (rows * input.width).max(1);
    let mut plane_chunks: Vec<_> = out.planes.iter_mut().map(|p| p.chunks_mut(chunk)).collect();
    let mut jobs = Vec::with_capacity(n.div_ceil(chunk));
    for (j, st) in out.status.chunks_mut(chunk).enumerate() {
        let outs: [&mut [f32]; Plane::COUNT] =
            std::array::from_fn(|k| plane_chunks[k].next().unwrap_or_default());
        jobs.push((j * chunk, st, outs));
    }
    out.counts = jobs
        .into_par_iter()
        .map(|(start, st, mut outs)| match input.regions {
            RegionIds::Single => run_job(input, tables, start, st, &mut outs, |_| 0),
            RegionIds::U8(r) => run_job(input, tables, start, st, &mut outs, |i| usize::from(r[i])),
            RegionIds::U16(r) => {
                run_job(input, tables, start, st, &mut outs, |i| usize::from(r[i]))
            }
        })
        .reduce(
            || [0u64; PixelStatus::COUNT],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        );
    Ok(())
}

/// One job: pixels `start..start + status.len()`; every sample of every plane is written.
#[inline(always)]
fn run_job(
    input: &MapInput<'_>,
    tables: &MapTables,
    start: usize,
    status: &mut [u8],
    outs: &mut [&mut [f32]; Plane::COUNT],
    region_of: impl Fn(usize) -> usize,
) -> [u64; PixelStatus::COUNT] {
    let mut counts = [0u64; PixelStatus::COUNT];
    let len = status.len();
    let rd = &input.r_direct[start..start + len];
    let ri = &input.r_indirect[start..start + len];
    let skip = input.skip.map(|m| &m[start..start + len]);
    for k in 0..len {
        let code = if skip.is_some_and(|m| m[k]) {
            PixelStatus::Masked
        } else {
            match tables.regions.get(region_of(start + k)) {
                None => PixelStatus::NoRegion,
                Some(t) => match t.pixel(f64::from(rd[k]), f64::from(ri[k])) {
                    Ok(v) => {
                        for (p, &x) in outs.iter_mut().zip(&v.values) {
                            p[k] = x as f32;
                        }
                        PixelStatus::Valid
                    }
                    Err(s) => s,
                },
            }
        };
        if code != PixelStatus::Valid {
            for p in outs.iter_mut() {
                p[k] = 0.0;
            }
        }
        status[k] = code as u8;
        counts[code as usize] += 1;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Medium, TwoLayer};
    use proptest::prelude::*;

    fn skin(interface: Interface, boundary: Boundary) -> RegionParams {
        RegionParams {
            sigma_t_prime1_per_mm: 3.0,
            thickness_mm: 0.1,
            sigma_t_prime2_per_mm: 1.5,
            eta: 1.4,
            interface,
            boundary,
        }
    }

    fn variants() -> Vec<RegionParams> {
        let mut v = Vec::new();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            v.push(skin(Interface::AirFaces, b));
            v.push(skin(Interface::IndexMatched { eta2: 1.4 }, b));
            v.push(skin(Interface::IndexMatched { eta2: 1.36 }, b));
        }
        v
    }

    fn one_region(
        p: RegionParams,
        rd: &[f32],
        ri: &[f32],
        skip: Option<&[bool]>,
    ) -> (MapSet, MapTables) {
        let tables = MapTables::new(&[p], DEFAULT_TABLE_TOLERANCE).unwrap();
        let input = MapInput {
            width: rd.len(),
            height: 1,
            r_direct: rd,
            r_indirect: ri,
            skip,
            regions: RegionIds::Single,
        };
        (compute_maps(&input, &tables).unwrap(), tables)
    }

    #[test]
    fn grid_matches_direct_root_finding() {
        for p in variants() {
            let mut rd = Vec::new();
            let mut ri = Vec::new();
            for i in 0..60 {
                for j in 0..60 {
                    rd.push(0.01 + 0.34 * i as f32 / 59.0);
                    ri.push(0.005 + 0.4 * j as f32 / 59.0);
                }
            }
            let (maps, _) = one_region(p, &rd, &ri, None);
            let mut valid = 0;
            for k in 0..rd.len() {
                let exact = exact_pixel(&p, f64::from(rd[k]), f64::from(ri[k]));
                let code = maps.status()[k];
                match exact {
                    Ok(v) => {
                        assert_eq!(code, PixelStatus::Valid as u8, "{p:?} pixel {k}");
                        valid += 1;
                        for plane in Plane::ALL {
                            let got = f64::from(maps.plane(plane)[k]);
                            let e = (got - v.get(plane)).abs();
                            assert!(e <= 1e-6, "{p:?} {plane:?} pixel {k}: {got} vs {v:?}");
                        }
                    }
                    Err(s) => {
                        assert_eq!(code, s as u8, "{p:?} pixel {k}");
                        assert!(Plane::ALL.iter().all(|&pl| maps.plane(pl)[k] == 0.0));
                    }
                }
            }
            // The grid covers both valid and KM-invalid pixels.
            assert!(valid > 250, "{p:?}: {valid}");
            assert!(maps.count(PixelStatus::KmInvalid) > 0, "{p:?}");
            assert_eq!(maps.count(PixelStatus::Valid), valid);
            // This thin slab's R1(α') peaks below α' = 1 with an index-matched classical bottom.
            let thin_classical = p.boundary == Boundary::Classical
                && matches!(p.interface, Interface::IndexMatched { .. });
            assert_eq!(
                maps.count(PixelStatus::DirectAmbiguous) > 0,
                thin_classical,
                "{p:?}"
            );
        }
    }

    #[test]
    fn km_invalid_pixels_are_flagged() {
        let p = skin(Interface::AirFaces, Boundary::Classical);
        let tables = MapTables::new(&[p], DEFAULT_TABLE_TOLERANCE).unwrap();
        let t = &tables.regions()[0];
        let rd = 0.1;
        let exact = slab_faces_from_reflectance(rd, 3.0, 0.1, 1.4, 1.4, Boundary::Classical)
            .unwrap()
            .totals;
        // R2 = 1 exactly at R_ind = T1²/(1 − R1): just above is invalid, just below valid.
        let edge = exact.transmittance.powi(2) / (1.0 - exact.reflectance);
        assert_eq!(t.pixel(rd, edge * 1.001), Err(PixelStatus::KmInvalid));
        let v = t.pixel(rd, edge * 0.999).unwrap();
        assert!(v.get(Plane::R2) < 1.0 && v.get(Plane::R2) > 0.99);
        // T1 = 0 (R1 = 0: no scattering in layer 1): R2 is undetermined.
        assert_eq!(t.pixel(0.0, 0.0), Err(PixelStatus::KmInvalid));
        assert_eq!(t.pixel(0.0, 0.1), Err(PixelStatus::KmInvalid));
    }

    #[test]
    fn masked_and_bad_inputs_are_zero_and_flagged() {
        let p = skin(
            Interface::IndexMatched { eta2: 1.4 },
            Boundary::PartialCurrent,
        );
        let rd = [
            0.2,
            0.2,
            f32::NAN,
            0.2,
            f32::INFINITY,
            -0.01,
            0.99,
            0.2,
            0.2,
        ];
        let ri = [0.2, 0.2, 0.2, f32::NAN, 0.2, 0.2, 0.2, 1.5, -f32::INFINITY];
        let skip = [false, true, false, false, false, false, false, false, false];
        let (maps, _) = one_region(p, &rd, &ri, Some(&skip));
        use PixelStatus::*;
        let want = [
            Valid,
            Masked,
            NonFinite,
            NonFinite,
            NonFinite,
            DirectOutOfRange,
            DirectOutOfRange,
            IndirectOutOfRange,
            NonFinite,
        ];
        for (k, w) in want.iter().enumerate() {
            assert_eq!(
                PixelStatus::from_code(maps.status()[k]),
                Some(*w),
                "pixel {k}"
            );
            if k > 0 {
                assert!(Plane::ALL.iter().all(|&pl| maps.plane(pl)[k] == 0.0), "{k}");
            }
        }
        assert!(maps.plane(Plane::Albedo2)[0] > 0.0);
        assert_eq!(maps.count(Valid), 1);
        assert_eq!(maps.count(NonFinite), 4);
        assert_eq!(maps.counts().iter().map(|c| c.1).sum::<u64>(), 9);
    }

    #[test]
    fn regions_select_their_parameters_and_unknown_ids_are_flagged() {
        let a = skin(Interface::AirFaces, Boundary::Classical);
        let b = RegionParams {
            sigma_t_prime1_per_mm: 5.0,
            thickness_mm: 0.15,
            ..a
        };
        let tables = MapTables::new(&[a, b], DEFAULT_TABLE_TOLERANCE).unwrap();
        let rd = [0.2f32; 4];
        let ri = [0.06f32; 4];
        let ids = [0u16, 1, 2, 0];
        let input = MapInput {
            width: 2,
            height: 2,
            r_direct: &rd,
            r_indirect: &ri,
            skip: None,
            regions: RegionIds::U16(&ids),
        };
        let maps = compute_maps(&input, &tables).unwrap();
        assert_eq!(maps.status(), &[0, 0, PixelStatus::NoRegion as u8, 0]);
        for (k, p) in [(0, a), (1, b), (3, a)] {
            let ex = exact_pixel(&p, 0.2f32.into(), 0.06f32.into()).unwrap();
            assert!((f64::from(maps.plane(Plane::T1)[k]) - ex.get(Plane::T1)).abs() < 1e-6);
        }
        assert_ne!(maps.plane(Plane::T1)[0], maps.plane(Plane::T1)[1]);
        // Plane sizes must agree.
        let bad = MapInput { width: 3, ..input };
        assert!(matches!(
            compute_maps(&bad, &tables),
            Err(FitError::PlaneSize { .. })
        ));
        assert!(MapTables::new(&[], 1e-9).is_err());
        let neg = RegionParams {
            thickness_mm: -1.0,
            ..a
        };
        let e = MapTables::new(&[a, neg], 1e-9).unwrap_err();
        assert!(e.to_string().contains("region 1"), "{e}");
        assert!(e.to_string().contains("thickness_mm"), "{e}");
    }

    #[test]
    fn forward_two_layer_round_trip() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(a1, a2, st1, st2, d, eta2) in &[
                (0.93, 0.987, 4.3, 1.52, 0.5, 1.4),
                (0.8, 0.95, 6.0, 2.0, 0.3, 1.36),
                (0.98, 0.999, 3.0, 1.0, 0.8, 1.44),
                (0.6, 0.9, 10.0, 3.0, 0.1, 1.4),
            ] {
                let top = Medium::from_albedo(a1, st1, 1.4).unwrap();
                let bottom = Medium::from_albedo(a2, st2, eta2).unwrap();
                let two = TwoLayer::index_matched(top, d, bottom, b).unwrap();
                let rd = two.direct_reflectance();
                let ri = two.indirect_reflectance();
                let p = RegionParams {
                    sigma_t_prime1_per_mm: st1,
                    thickness_mm: d,
                    sigma_t_prime2_per_mm: st2,
                    eta: 1.4,
                    interface: Interface::IndexMatched { eta2 },
                    boundary: b,
                };
                let tables = MapTables::new(&[p], DEFAULT_TABLE_TOLERANCE).unwrap();
                // In f64 through the tables (the planes add f32 rounding on top).
                let v = tables.regions()[0].pixel(rd, ri).unwrap();
                let what = format!("{b:?} α' {a1}/{a2}");
                assert!((v.get(Plane::Albedo1) - a1).abs() <= 1e-6, "{what}: {v:?}");
                assert!((v.get(Plane::Albedo2) - a2).abs() <= 1e-6, "{what}: {v:?}");
                let sa2 = (1.0 - a2) * st2;
                assert!((v.get(Plane::SigmaA2PerMm) - sa2).abs() <= 1e-6, "{what}");
                let t1 = two.top().diffusion().total_transmittance();
                assert!((v.get(Plane::T1) - t1).abs() <= 1e-6, "{what}");
                // And through the f32 planes.
                let (maps, _) = one_region(p, &[rd as f32], &[ri as f32], None);
                assert_eq!(maps.status()[0], 0);
                assert!((f64::from(maps.plane(Plane::Albedo1)[0]) - a1).abs() <= 1e-5);
            }
        }
    }

    /// Regression (proptest, CI of stop 13): a thin, weakly scattering top layer over an
    /// index-matched bottom of η2 = 1.494 stalled the slab table at 1.5e-5 against the asked
    /// 1e-9 at its knot cap, and the maps refused the region outright. Now the table is kept
    /// with its measured error, which says so.
    #[test]
    fn a_table_that_stalls_at_its_cap_is_kept_with_its_error() {
        let p = RegionParams {
            sigma_t_prime1_per_mm: 0.6093741083172777,
            thickness_mm: 1.1216657002580552,
            sigma_t_prime2_per_mm: 0.3,
            eta: 1.4,
            interface: Interface::IndexMatched {
                eta2: 1.4940650041136088,
            },
            boundary: Boundary::Classical,
        };
        let (maps, tables) = one_region(p, &[0.0, 0.1], &[0.0, 0.3], None);
        let (slab, dipole) = tables.regions()[0].measured_error();
        assert!(!(slab.met() && dipole.met()), "{slab:?} {dipole:?}");
        let worst = slab.worst().max(dipole.worst());
        assert!(worst.is_finite() && worst < 1e-3, "{worst}");
        for plane in Plane::ALL {
            assert!(maps.plane(plane).iter().all(|x| x.is_finite()));
        }
    }

    proptest! {
        // Every case builds its own tables (~20 ms): 64 cases keep the suite fast.
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn outputs_are_finite_and_in_range(
            rd in prop_oneof![0.0f32..0.6, Just(f32::NAN), -1.0f32..2.0],
            ri in prop_oneof![0.0f32..0.8, Just(f32::INFINITY), -1.0f32..2.0],
            st1 in 0.5f64..30.0,
            d in 0.05f64..2.0,
            st2 in 0.3f64..10.0,
            eta2 in 1.3f64..1.5,
            pc in any::<bool>(),
            matched in any::<bool>(),
        ) {
            let p = RegionParams {
                sigma_t_prime1_per_mm: st1,
                thickness_mm: d,
                sigma_t_prime2_per_mm: st2,
                eta: 1.4,
                interface: if matched { Interface::IndexMatched { eta2 } } else { Interface::AirFaces },
                boundary: if pc { Boundary::PartialCurrent } else { Boundary::Classical },
            };
            let (maps, tables) = one_region(p, &[rd, 0.1], &[ri, 0.3], None);
            // A table at its knot cap is kept with its measured error (4× for the error between
            // its check points).
            let (slab, dipole) = tables.regions()[0].measured_error();
            let allowed = 1e-6f64.max(4.0 * slab.worst().max(dipole.worst()));
            for plane in Plane::ALL {
                for &x in maps.plane(plane) {
                    prop_assert!(x.is_finite() && x >= 0.0, "{:?} {}", plane, x);
                }
            }
            for k in 0..2 {
                let r2 = maps.plane(Plane::R2)[k];
                prop_assert!((0.0..=1.0).contains(&r2));
                for a in [Plane::Albedo1, Plane::Albedo2, Plane::T1] {
                    prop_assert!((0.0..=1.0).contains(&maps.plane(a)[k]));
                }
                let valid = maps.status()[k] == 0;
                let exact = exact_pixel(&p, f64::from([rd, 0.1][k]), f64::from([ri, 0.3][k]));
                // The tables agree with root finding on validity except within rounding of the
                // KM edge, and on the values where both are valid.
                if let (true, Ok(v)) = (valid, exact) {
                    for plane in Plane::ALL {
                        let e = (f64::from(maps.plane(plane)[k]) - v.get(plane)).abs();
                        prop_assert!(e <= allowed * (1.0 + v.get(plane)), "{:?} {}", plane, e);
                    }
                }
            }
        }
    }
}
