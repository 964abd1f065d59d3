//! The simulated rig: a face-like subject, projector optics, long-range skin transport and a
//! camera sensor, with ground truth. Pure math: no devices, no I/O, no clock; deterministic for a
//! given seed. The model and its formulas are in docs/simulator.md.
//!
//! Pipeline of one frame (`drive` = the 8-bit raster the projector window shows):
//! 1. emission `E = P ∗ gain_c·(b + (1 − b)·(v/255)^γ)` on the subject (= projector) grid, P the
//!    projector's Gaussian blur;
//! 2. subject radiance `L = ρd·E + t·(K ∗ (t·E))` per channel, K by FFT (two-layer mode with
//!    the top layer's spread: `L = s·(Kd ∗ (s·E)) + t·(K ∗ (t·E))`, `s = √ρd`);
//! 3. camera: `L` integrated over each camera pixel's footprint through `projector_from_camera`,
//!    camera Gaussian blur, scaled to DN (`render_radiance`);
//! 4. sensor noise, offset, quantisation, saturation (`capture`).
//!
//! Everything expensive that does not depend on the frame (scene maps, FFT plans, kernel spectra,
//! warp taps, ground truth) is built once in [`SimRig::new`].

pub mod optics;
pub mod rng;
pub mod scene;
pub mod sensor;
pub mod settings;
pub mod skin;
pub mod transport;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::image::{Image, ImageError, Mask};

pub use settings::{
    FaultSettings, GaussianTerm, GeometrySettings, SceneChannel, SceneSettings, SimCameraSettings,
    SimProjectorSettings, SkinParams, TransportKernel,
};
pub use skin::{
    KernelSource, SkinBoundary, SkinKernel, TwoLayerChannel, TwoLayerMedia, TwoLayerSkin,
    TwoLayerTruth,
};

use optics::{blur_plane, gaussian_kernel_1d, Edge, Homography, Warp, PAD};
use rng::{Rng, Stream};
use scene::SceneMaps;
use sensor::Sensor;
use skin::ChannelSkin;
use transport::{SampledKernel, Transport};

/// Errors of the simulator.
#[derive(Debug, Error)]
pub enum SimError {
    /// A setting is out of range or inconsistent.
    #[error("invalid simulator setting `{key}` = {value}: {reason}")]
    Setting {
        key: String,
        value: String,
        reason: String,
    },
    /// The drive raster does not match the projector.
    #[error(
        "drive raster for {what} has {got} bytes; the {width}x{height} projector needs {expected} \
         (one byte per pixel, row-major)"
    )]
    DriveSize {
        what: String,
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    /// A capture asked for an impossible exposure.
    #[error(
        "exposure_us = {} for capture {capture_index}: must be finite and in (0, 1e8]",
        crate::num::Num(*.value)
    )]
    Exposure { capture_index: u64, value: f64 },
    /// Building an image failed (a bug if it happens: shapes are validated up front).
    #[error("simulator image: {0}")]
    Image(#[from] ImageError),
}

/// Everything that defines a simulated rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Seed of every random stream (noise, faults, scene texture).
    pub seed: u64,
    pub scene: SceneSettings,
    pub projector: SimProjectorSettings,
    pub camera: SimCameraSettings,
    pub geometry: GeometrySettings,
    pub faults: FaultSettings,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            scene: SceneSettings::default(),
            projector: SimProjectorSettings::default(),
            camera: SimCameraSettings::default(),
            geometry: GeometrySettings::default(),
            faults: FaultSettings::default(),
        }
    }
}

impl SimConfig {
    /// Validates every part, then that the camera sees the projector frame: all camera corners
    /// must map to finite projector points and the camera centre must land inside the frame.
    pub fn validate(&self) -> Result<(), SimError> {
        self.scene.validate()?;
        self.projector.validate()?;
        self.camera.validate()?;
        self.geometry.validate()?;
        self.faults.validate()?;
        let geo_err = |reason: String| SimError::Setting {
            key: "geometry.camera_from_projector".into(),
            value: format!("{:?}", self.geometry.camera_from_projector),
            reason,
        };
        let pfc = Homography::new(self.geometry.camera_from_projector)
            .inverse()
            .ok_or_else(|| geo_err("the homography is singular".into()))?;
        let (cw, ch) = (self.camera.width as f64, self.camera.height as f64);
        for (x, y) in [(0.0, 0.0), (cw, 0.0), (0.0, ch), (cw, ch)] {
            if pfc.apply(x, y).is_none() {
                return Err(geo_err(format!(
                    "camera corner ({x}, {y}) maps to infinity (the subject plane is behind it)"
                )));
            }
        }
        let (pw, ph) = (self.projector.width as f64, self.projector.height as f64);
        match pfc.apply(cw / 2.0, ch / 2.0) {
            Some((u, v)) if (0.0..pw).contains(&u) && (0.0..ph).contains(&v) => Ok(()),
            other => Err(geo_err(format!(
                "the camera centre maps to {other:?}, outside the {pw}x{ph} projector frame"
            ))),
        }
    }
}

/// What the camera does with capture `k` (the device wrapper acts on it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Fault {
    /// A normal frame.
    None,
    /// The frame is lost (the camera counts it, nothing is delivered: a counter gap).
    Drop,
    /// The previous buffer is delivered again (a repeated counter).
    Stale,
    /// The frame is delivered `faults.late_ms` late, after the capture loop's timeout: it
    /// arrives while the loop waits for the retry's frame.
    Late,
}

/// The true rig parameters, for the manifest and for judging estimators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimTruth {
    /// The whole configuration the rig was built from.
    pub config: SimConfig,
    /// Inverse of `config.geometry.camera_from_projector`.
    pub projector_from_camera: [[f64; 3]; 3],
    /// Linear size of a projector pixel on the camera at the camera centre (camera px).
    pub camera_px_per_projector_px: f64,
    /// Subject size of one camera pixel at the camera centre, mm.
    pub pitch_mm_per_camera_px: f64,
    /// DN above offset per unit subject radiance at `config.camera.exposure_us`, per output
    /// channel (for mono: per unit of the mono-weighted radiance).
    pub dn_per_unit_radiance: Vec<f64>,
    /// Saturation level, DN.
    pub full_scale_dn: f64,
    /// Padded FFT grid used for the transport.
    pub fft_size: (usize, usize),
    /// Two-layer mode: the true layer parameters per channel (R, G, B), the totals the scene was
    /// scaled to and the sampled kernels' extent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub two_layer: Option<Vec<TwoLayerTruth>>,
    /// Two-layer mode with regions of their own layers: every medium, plain skin first (whose
    /// channels are `two_layer`), then each such region's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub two_layer_media: Option<Vec<MediumTruth>>,
}

/// One two-layer medium of the scene and the region it fills.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MediumTruth {
    /// The region (`skin`, `forehead`, `cheeks`); plain skin also fills every region without
    /// layers of its own.
    pub region: String,
    /// Per channel R, G, B.
    pub channels: Vec<TwoLayerTruth>,
}

impl SimTruth {
    /// The true layers (per channel R, G, B) of the medium under camera point `(x, y)`: the
    /// one with the largest weight there; plain skin's where no region has layers of its own
    /// or the point is off the projector frame. `None` without two-layer skin.
    pub fn two_layer_at(&self, x: f64, y: f64) -> Option<Vec<TwoLayerTruth>> {
        let base = self.two_layer.clone()?;
        let Some(media) = self.two_layer_media.as_ref().filter(|m| m.len() > 1) else {
            return Some(base);
        };
        let p = &self.config.projector;
        let (w, h) = (p.width as usize, p.height as usize);
        let Some((u, v)) = optics::Homography::new(self.projector_from_camera).apply(x, y) else {
            return Some(base);
        };
        let (_, _, weights) = scene::layout_at(&self.config.scene, w, h, u, v);
        let own: Vec<(usize, &MediumTruth)> = media
            .iter()
            .skip(1)
            .filter_map(|m| Some((scene::REGIONS.iter().position(|r| *r == m.region)?, m)))
            .collect();
        let base_weight = 1.0 - own.iter().map(|(r, _)| weights[*r]).sum::<f64>();
        let best = own
            .iter()
            .max_by(|a, b| weights[a.0].total_cmp(&weights[b.0]))
            .filter(|(r, _)| weights[*r] > base_weight);
        Some(best.map_or(base, |(_, m)| m.channels.clone()))
    }

    /// Period on the subject, in mm, of a pattern with period `period_px` projector pixels.
    pub fn period_mm(&self, period_px: f64) -> f64 {
        period_px * self.config.scene.pitch_mm_per_px
    }

    /// Subject size of one camera pixel at camera point `(x, y)` along the unit direction
    /// `(dx, dy)`, mm: the keystone makes it vary over the image (±0.27 % at ±6.5 mm from the
    /// centre on the default rig), which `pitch_mm_per_camera_px` (the centre's) does not
    /// show. `None` where the homography does not map the point.
    pub fn mm_per_camera_px_at(&self, x: f64, y: f64, (dx, dy): (f64, f64)) -> Option<f64> {
        let h = optics::Homography::new(self.projector_from_camera);
        let (u0, v0) = h.apply(x - 0.5 * dx, y - 0.5 * dy)?;
        let (u1, v1) = h.apply(x + 0.5 * dx, y + 0.5 * dy)?;
        Some((u1 - u0).hypot(v1 - v0) * self.config.scene.pitch_mm_per_px)
    }

    /// Fraction of channel `channel`'s global transport a pattern of spatial frequency
    /// `freq_per_mm` (cycles/mm on the subject) leaks into "direct": K̂(f).
    ///
    /// In two-layer mode this is the continuous indirect kernel's Î(2πf)/Î(0) (the kernels are
    /// rebuilt from the recorded settings; NaN if that fails, which it cannot for a rig that was
    /// built from this configuration).
    pub fn kernel_mtf(&self, channel: SceneChannel, freq_per_mm: f64) -> f64 {
        match &self.config.scene.two_layer {
            Some(t) => t
                .kernel(channel)
                .map_or(f64::NAN, |k| k.indirect_mtf(freq_per_mm)),
            None => self.config.scene.kernel.mtf(channel, freq_per_mm),
        }
    }

    /// K̂d(f) of channel `channel`'s direct kernel: R̂1(2πf)/R1 of the continuous top-layer
    /// profile in two-layer mode with `direct_spread`, else 1 (local direct light); NaN if the
    /// recorded settings do not rebuild the kernels.
    pub fn direct_kernel_mtf(&self, channel: SceneChannel, freq_per_mm: f64) -> f64 {
        match &self.config.scene.two_layer {
            Some(t) if t.direct_spread => t
                .kernel(channel)
                .map_or(f64::NAN, |k| k.direct_mtf(freq_per_mm)),
            _ => 1.0,
        }
    }
}

/// What stands in front of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Subject {
    /// The simulated face.
    Scene,
    /// A white diffuse reference target filling the view: purely local reflectance
    /// `reflectance` (no subsurface transport), like a Spectralon tile.
    WhiteTarget { reflectance: f64 },
}

impl Subject {
    fn validate(&self) -> Result<(), SimError> {
        match *self {
            Subject::Scene => Ok(()),
            Subject::WhiteTarget { reflectance } => {
                if reflectance.is_finite() && reflectance > 0.0 && reflectance <= 1.0 {
                    Ok(())
                } else {
                    Err(SimError::Setting {
                        key: "white_target.reflectance".into(),
                        value: reflectance.to_string(),
                        reason: "must be in (0, 1]".into(),
                    })
                }
            }
        }
    }
}

/// Ground truth of a scene at the configured exposure, in camera DN above the black offset.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// Direct image under full emission 1, no black level: camera(ρd), or in two-layer mode with
    /// the direct spread camera(s·(Kd ∗ s)), `s = √ρd` (the top layer's light).
    pub direct: Image,
    /// Global image under full emission 1: camera(t·(K ∗ t)).
    pub global: Image,
    /// True where the camera pixel's centre sees the background (outside the face outline).
    pub background: Mask,
    /// The rig parameters.
    pub params: SimTruth,
}

/// A built simulated rig; cheap to share across threads (`&self` methods only).
#[derive(Debug)]
pub struct SimRig {
    cfg: SimConfig,
    pw: usize,
    ph: usize,
    cw: usize,
    ch: usize,
    cc: usize,
    emission_lut: [f32; 256],
    proj_kernel: Vec<f32>,
    cam_kernel: Vec<f32>,
    scene: SceneMaps,
    transport: Transport,
    warp: Warp,
    /// DN per unit radiance at the default exposure, per output channel.
    dn_scale: Vec<f64>,
    sensor: Sensor,
    truth: GroundTruth,
    /// Two-layer mode: each channel's model and sampled kernel (plain skin's).
    skin: Option<[ChannelSkin; 3]>,
    /// Per channel, the transport kernels of the global light and the weight each applies
    /// with at the light's exit (`None`: everywhere).
    indirect_groups: [Vec<KernelGroup>; 3],
    /// The same for the direct light (two-layer mode with the direct spread).
    direct_groups: [Vec<KernelGroup>; 3],
    /// Two-layer mode with the direct spread: `s = √ρd` per channel on the projector grid (the
    /// direct kernels are transport kernels 3, 4, 5).
    direct_sqrt: Option<[Vec<f32>; 3]>,
}

/// A transport kernel and where it applies.
#[derive(Debug)]
struct KernelGroup {
    kernel: usize,
    /// Weight per projector pixel of the exit point (`None`: 1 everywhere).
    weights: Option<Vec<f32>>,
}

/// Which light paths to render (ground truth needs them apart).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Paths {
    Both,
    Direct,
    Global,
}

/// The kernel of `taps`, appended to `kernels` unless an identical one is there.
fn kernel_index(kernels: &mut Vec<SampledKernel>, radius_px: usize, taps: &[f64]) -> usize {
    match kernels
        .iter()
        .position(|k| k.radius_px == radius_px && k.taps == taps)
    {
        Some(i) => i,
        None => {
            kernels.push(SampledKernel {
                radius_px,
                taps: taps.to_vec(),
            });
            kernels.len() - 1
        }
    }
}

/// Per channel, which kernels transport the global and the direct light and with what weight
/// at the exit point. One medium (or none: the Gaussian scene): its kernels everywhere, as
/// `kernels` lists them (indirect 0..3, direct 3..6). Regions with layers of their own add
/// their kernels (media sharing a kernel share its convolution) and weight each medium by its
/// region's share of the pixel: the light leaving a pixel is transported by the kernel of the
/// medium it leaves through, wherever it entered, so a line's light crossing into another band
/// still arrives (a medium's light is not cut off at its edge, unlike a face's outline).
fn kernel_groups(
    scene: &SceneSettings,
    pw: usize,
    ph: usize,
    media: &[(usize, [ChannelSkin; 3])],
    kernels: &mut Vec<SampledKernel>,
) -> ([Vec<KernelGroup>; 3], [Vec<KernelGroup>; 3]) {
    let spread = media
        .first()
        .is_some_and(|(_, c)| c.iter().all(|c| c.direct.is_some()));
    let single = |k: usize| {
        vec![KernelGroup {
            kernel: k,
            weights: None,
        }]
    };
    if media.len() <= 1 {
        let direct = std::array::from_fn(|c| if spread { single(3 + c) } else { Vec::new() });
        return (std::array::from_fn(single), direct);
    }
    let regions = scene::region_weights(scene, pw, ph);
    let mut weights: Vec<Vec<f32>> = media.iter().map(|(r, _)| regions[*r].clone()).collect();
    let own: Vec<f32> = (0..pw * ph)
        .map(|i| weights.iter().skip(1).map(|w| w[i]).sum())
        .collect();
    weights[0] = own.iter().map(|o| (1.0 - o).max(0.0)).collect();
    let group = |c: usize, direct: bool, kernels: &mut Vec<SampledKernel>| {
        let mut out: Vec<KernelGroup> = Vec::new();
        for ((_, chans), w) in media.iter().zip(&weights) {
            let ch = &chans[c];
            let (r, taps) = match (&ch.direct, direct) {
                (Some(d), true) => (d.radius_px, &d.taps),
                (None, true) => continue,
                _ => (ch.radius_px, &ch.taps),
            };
            let k = kernel_index(kernels, r, taps);
            match out.iter_mut().find(|g| g.kernel == k) {
                Some(g) => {
                    if let Some(gw) = g.weights.as_mut() {
                        gw.iter_mut().zip(w).for_each(|(a, b)| *a += b);
                    }
                }
                None => out.push(KernelGroup {
                    kernel: k,
                    weights: Some(w.clone()),
                }),
            }
        }
        // One kernel for every medium: no weights to apply.
        if out.len() == 1 {
            out[0].weights = None;
        }
        out
    };
    let indirect = std::array::from_fn(|c| group(c, false, kernels));
    let direct = std::array::from_fn(|c| {
        if spread {
            group(c, true, kernels)
        } else {
            Vec::new()
        }
    });
    (indirect, direct)
}

impl SimRig {
    /// Validates `cfg` and builds scene maps, FFT plans, kernel spectra, warp taps and the ground
    /// truth.
    pub fn new(cfg: &SimConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let p = &cfg.projector;
        let c = &cfg.camera;
        let (pw, ph) = (p.width as usize, p.height as usize);
        let (cw, ch, cc) = (c.width as usize, c.height as usize, c.channels as usize);
        let mut emission_lut = [0f32; 256];
        for (v, e) in emission_lut.iter_mut().enumerate() {
            let g = (v as f64 / 255.0).powf(p.gamma);
            *e = (p.black_level + (1.0 - p.black_level) * g) as f32;
        }
        let pitch = cfg.scene.pitch_mm_per_px;
        let media = match &cfg.scene.two_layer {
            Some(t) => skin::build_media(t, &cfg.scene, pitch)?,
            None => Vec::new(),
        };
        let skin: Option<[ChannelSkin; 3]> = media.first().map(|(_, c)| c.clone());
        let too_wide = |(nx, ny): (usize, usize)| SimError::Setting {
            key: if skin.is_some() {
                "scene.two_layer.max_radius_mm".into()
            } else {
                "scene.kernel".into()
            },
            value: format!("widest kernel at pitch {pitch} mm/px"),
            reason: format!(
                "needs a {nx}x{ny} FFT grid (limit {}); use a coarser pitch or narrower kernel",
                transport::MAX_FFT_AXIS
            ),
        };
        // Check the grid before sampling: a too-wide kernel would also be huge to sample.
        let radius_px = match &skin {
            Some(_) => media
                .iter()
                .flat_map(|(_, c)| c.iter().map(|c| c.radius_px))
                .max()
                .unwrap_or(1),
            None => SceneChannel::ALL
                .iter()
                .map(|&chn| {
                    let terms: Vec<(f64, f64)> = cfg
                        .scene
                        .kernel
                        .channel(chn)
                        .iter()
                        .map(|t| (t.weight, t.sigma_mm / pitch))
                        .collect();
                    transport::kernel_radius_px(&terms)
                })
                .max()
                .unwrap_or(1),
        };
        transport::padded_size_for(pw, ph, radius_px).map_err(too_wide)?;
        let kernels: Vec<SampledKernel> = match &skin {
            // The indirect kernels, then (direct spread) the direct ones: both fit the padding of
            // the widest, as the direct kernel is far narrower than the indirect.
            Some(chans) => chans
                .iter()
                .map(|c| SampledKernel {
                    radius_px: c.radius_px,
                    taps: c.taps.clone(),
                })
                .chain(chans.iter().filter_map(|c| {
                    c.direct.as_ref().map(|d| SampledKernel {
                        radius_px: d.radius_px,
                        taps: d.taps.clone(),
                    })
                }))
                .collect(),
            None => SceneChannel::ALL
                .iter()
                .map(|&chn| {
                    let terms: Vec<(f64, f64)> = cfg
                        .scene
                        .kernel
                        .channel(chn)
                        .iter()
                        .map(|t| (t.weight, t.sigma_mm / pitch))
                        .collect();
                    let r = transport::kernel_radius_px(&terms);
                    SampledKernel {
                        radius_px: r,
                        taps: transport::sampled_kernel(&terms, r),
                    }
                })
                .collect(),
        };
        let mut kernels = kernels;
        let (indirect_groups, direct_groups) =
            kernel_groups(&cfg.scene, pw, ph, &media, &mut kernels);
        let transport = Transport::from_sampled(pw, ph, &kernels).map_err(too_wide)?;
        let cfp = Homography::new(cfg.geometry.camera_from_projector);
        let pfc = cfp.inverse().ok_or_else(|| SimError::Setting {
            key: "geometry.camera_from_projector".into(),
            value: format!("{:?}", cfg.geometry.camera_from_projector),
            reason: "the homography is singular".into(),
        })?;
        let warp = Warp::new(&pfc, cw, ch, pw, ph, c.supersample as usize);
        let base = c.exposure_us * c.electrons_per_unit_radiance_per_us * c.gain_dn_per_e;
        let dn_scale: Vec<f64> = if cc == 3 {
            c.response_rgb.iter().map(|r| base * r).collect()
        } else {
            vec![base]
        };
        let scene = match &skin {
            Some(_) => SceneMaps::new(&skin::scaled_scene(&cfg.scene, &media), pw, ph, cfg.seed),
            None => SceneMaps::new(&cfg.scene, pw, ph, cfg.seed),
        };
        let spread = skin
            .as_ref()
            .is_some_and(|c| c.iter().all(|c| c.direct.is_some()));
        let direct_sqrt = spread.then(|| {
            scene.direct.clone().map(|mut v| {
                v.iter_mut().for_each(|x| *x = x.max(0.0).sqrt());
                v
            })
        });
        let (cx, cy) = (cw as f64 / 2.0, ch as f64 / 2.0);
        let cam_area_per_proj = pfc
            .apply(cx, cy)
            .and_then(|(u, v)| cfp.area_scale_at(u, v))
            .unwrap_or(1.0);
        let camera_px_per_projector_px = cam_area_per_proj.sqrt();
        let params = SimTruth {
            config: cfg.clone(),
            projector_from_camera: pfc.matrix(),
            camera_px_per_projector_px,
            pitch_mm_per_camera_px: pitch / camera_px_per_projector_px,
            dn_per_unit_radiance: dn_scale.clone(),
            full_scale_dn: c.full_scale_dn(),
            fft_size: transport.padded_size(),
            two_layer: skin
                .as_ref()
                .map(|c| c.iter().map(|c| c.truth.clone()).collect()),
            two_layer_media: (media.len() > 1).then(|| {
                media
                    .iter()
                    .map(|(r, c)| MediumTruth {
                        region: scene::REGIONS[*r].to_string(),
                        channels: c.iter().map(|c| c.truth.clone()).collect(),
                    })
                    .collect()
            }),
        };
        let placeholder = GroundTruth {
            direct: Image::zeros(cw, ch, cc)?,
            global: Image::zeros(cw, ch, cc)?,
            background: Mask::new(cw, ch, true),
            params,
        };
        let mut rig = Self {
            cfg: cfg.clone(),
            pw,
            ph,
            cw,
            ch,
            cc,
            emission_lut,
            proj_kernel: gaussian_kernel_1d(p.blur_sigma_px),
            cam_kernel: gaussian_kernel_1d(c.blur_sigma_px),
            scene,
            transport,
            warp,
            dn_scale,
            sensor: Sensor::new(c),
            truth: placeholder,
            skin,
            indirect_groups,
            direct_groups,
            direct_sqrt,
        };
        rig.truth = rig.compute_ground_truth()?;
        tracing::debug!(
            fft = ?rig.truth.params.fft_size,
            camera_px_per_projector_px,
            "simulated rig built"
        );
        Ok(rig)
    }

    /// The configuration the rig was built from.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Projector `(width, height)` in pixels: the drive raster is `width·height` bytes.
    pub fn projector_size(&self) -> (u32, u32) {
        (self.cfg.projector.width, self.cfg.projector.height)
    }

    /// Camera frame shape `(width, height, channels)`.
    pub fn camera_shape(&self) -> (usize, usize, usize) {
        (self.cw, self.ch, self.cc)
    }

    /// Ground truth (computed once, at construction).
    pub fn ground_truth(&self) -> &GroundTruth {
        &self.truth
    }

    /// K̂(f) of a scene channel's transport kernel at `freq_per_mm` cycles per mm on the subject.
    /// In two-layer mode, of the continuous normalised indirect kernel.
    pub fn kernel_mtf(&self, channel: SceneChannel, freq_per_mm: f64) -> f64 {
        match &self.skin {
            Some(chans) => chans[channel.index()].mtf(freq_per_mm),
            None => self.cfg.scene.kernel.mtf(channel, freq_per_mm),
        }
    }

    /// Two-layer mode: the sampled kernel's line profile `Σ_y K(x, y)/pitch` (1/mm, unit
    /// area) at offsets `x = (i − r)·pitch`, `i = 0..2r+1`, and `r`; else `None`. This is the
    /// simulator's exact transport across a line, truncation included.
    pub fn two_layer_line_kernel(&self, channel: SceneChannel) -> Option<(Vec<f64>, usize)> {
        let c = &self.skin.as_ref()?[channel.index()];
        Some((self.line_of(&c.taps, c.radius_px), c.radius_px))
    }

    /// Two-layer mode with the direct spread: the direct kernel's line profile, as
    /// [`SimRig::two_layer_line_kernel`]; else `None`.
    pub fn two_layer_direct_line_kernel(&self, channel: SceneChannel) -> Option<(Vec<f64>, usize)> {
        let d = self.skin.as_ref()?[channel.index()].direct.as_ref()?;
        Some((self.line_of(&d.taps, d.radius_px), d.radius_px))
    }

    /// Two-layer mode with the direct spread: the sampled direct kernel `(radius_px, taps)`
    /// (row-major `(2r+1)²`, summing to 1); else `None`.
    pub fn two_layer_direct_kernel(&self, channel: SceneChannel) -> Option<(usize, &[f64])> {
        let d = self.skin.as_ref()?[channel.index()].direct.as_ref()?;
        Some((d.radius_px, &d.taps))
    }

    /// K̂d(f) of a scene channel's direct kernel at `freq_per_mm` cycles/mm: R̂1(2πf)/R1 of the
    /// continuous top-layer profile in two-layer mode with the direct spread, else 1 (local).
    pub fn direct_kernel_mtf(&self, channel: SceneChannel, freq_per_mm: f64) -> f64 {
        match &self.skin {
            Some(chans) => chans[channel.index()].direct_mtf(freq_per_mm),
            None => 1.0,
        }
    }

    fn line_of(&self, taps: &[f64], radius_px: usize) -> Vec<f64> {
        let side = 2 * radius_px + 1;
        let pitch = self.cfg.scene.pitch_mm_per_px;
        (0..side)
            .map(|i| (0..side).map(|j| taps[j * side + i]).sum::<f64>() / pitch)
            .collect()
    }

    /// Two-layer mode: the diffusion model of a scene channel's layers, else `None` (the
    /// rendered kernels only with `kernels = "diffusion"`; see [`SimRig::two_layer_kernel`]).
    pub fn two_layer_model(&self, channel: SceneChannel) -> Option<&crate::model::TwoLayer> {
        self.skin.as_ref().map(|c| &c[channel.index()].model)
    }

    /// Two-layer mode: the continuous kernels plain skin's channel is rendered with, else
    /// `None`.
    pub fn two_layer_kernel(&self, channel: SceneChannel) -> Option<&skin::SkinKernel> {
        self.skin.as_ref().map(|c| &c[channel.index()].kernel)
    }

    /// The ground truth split as a separation would split it: per medium (in
    /// `SimTruth::two_layer_media` order, plain skin alone without it) and channel, the share
    /// of the medium's light (direct + global) that the separation calls direct. Returns the
    /// `(direct, global)` images, which sum to the truth's direct + global; each pixel's share
    /// is its media's, weighted by their part of the pixel on the subject.
    pub fn split_ground_truth(
        &self,
        direct_share: &[[f64; 3]],
    ) -> Result<(Image, Image), SimError> {
        let (pw, ph) = (self.pw, self.ph);
        let n = pw * ph;
        let mut share: [Vec<f32>; 3] = std::array::from_fn(|_| vec![0f32; n]);
        match &self.truth.params.two_layer_media {
            Some(media) if media.len() > 1 => {
                let regions = scene::region_weights(&self.cfg.scene, pw, ph);
                let mut own = vec![0f32; n];
                for (m, sh) in media.iter().zip(direct_share).skip(1) {
                    let Some(r) = scene::REGIONS.iter().position(|r| *r == m.region) else {
                        continue;
                    };
                    for i in 0..n {
                        own[i] += regions[r][i];
                        for c in 0..3 {
                            share[c][i] += regions[r][i] * sh[c] as f32;
                        }
                    }
                }
                let base = direct_share.first().copied().unwrap_or([0.0; 3]);
                for i in 0..n {
                    for c in 0..3 {
                        share[c][i] += (1.0 - own[i]).max(0.0) * base[c] as f32;
                    }
                }
            }
            _ => {
                let base = direct_share.first().copied().unwrap_or([0.0; 3]);
                for c in 0..3 {
                    share[c].iter_mut().for_each(|v| *v = base[c] as f32);
                }
            }
        }
        let mut e1 = vec![1f32; n];
        blur_plane(&mut e1, pw, ph, &self.proj_kernel, Edge::Zero);
        let mut planes = self.subject_radiance(&e1, Paths::Both);
        let ppw = pw + 2 * PAD;
        let mut direct = planes.clone();
        for c in 0..3 {
            for y in 0..ph {
                for x in 0..pw {
                    let i = (y + PAD) * ppw + PAD + x;
                    direct[c][i] *= share[c][y * pw + x];
                    planes[c][i] -= direct[c][i];
                }
            }
        }
        Ok((self.camera_image(&direct)?, self.camera_image(&planes)?))
    }

    /// Mean noise-free white level (direct + global) over the face, DN above offset, averaged over
    /// channels: the reference level for [`SimCameraSettings::with_relative_noise`].
    pub fn white_level_dn(&self) -> f64 {
        let gt = &self.truth;
        let mut sum = 0.0f64;
        let mut n = 0usize;
        for (p, &bg) in gt.background.data().iter().enumerate() {
            if bg {
                continue;
            }
            for c in 0..self.cc {
                let i = p * self.cc + c;
                let d = gt.direct.data().get(i).copied().unwrap_or(0.0);
                let g = gt.global.data().get(i).copied().unwrap_or(0.0);
                sum += (d + g) as f64;
                n += 1;
            }
        }
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }

    /// Noise-free camera image of `drive` at the configured exposure, DN above the black offset
    /// (not quantised, no nonlinearity, no saturation).
    pub fn render_radiance(&self, drive: &[u8]) -> Result<Image, SimError> {
        self.render_radiance_of(Subject::Scene, drive)
    }

    /// [`SimRig::render_radiance`] of another subject (the white reference target).
    pub fn render_radiance_of(&self, subject: Subject, drive: &[u8]) -> Result<Image, SimError> {
        subject.validate()?;
        let emission = self.emission(drive, "render")?;
        self.render_subject(subject, &emission, Paths::Both)
    }

    /// A camera frame of `drive`: noise from stream `(seed, capture_index)`, black offset,
    /// nonlinearity, quantisation and saturation. `exposure_us` scales the signal linearly from
    /// the configured exposure.
    pub fn capture(
        &self,
        drive: &[u8],
        exposure_us: f64,
        capture_index: u64,
    ) -> Result<Image, SimError> {
        self.capture_of(Subject::Scene, drive, exposure_us, capture_index)
    }

    /// [`SimRig::capture`] with `subject` in front of the rig (the white reference target
    /// replaces the face; camera, projector and noise stay the same).
    pub fn capture_of(
        &self,
        subject: Subject,
        drive: &[u8],
        exposure_us: f64,
        capture_index: u64,
    ) -> Result<Image, SimError> {
        subject.validate()?;
        self.check_exposure(exposure_us, capture_index)?;
        let emission = self.emission(drive, &format!("capture {capture_index}"))?;
        let mut img = self.render_subject(subject, &emission, Paths::Both)?;
        let ratio = (exposure_us / self.cfg.camera.exposure_us) as f32;
        if ratio != 1.0 {
            img.data_mut().par_iter_mut().for_each(|v| *v *= ratio);
        }
        self.sensor.expose(
            img.data_mut(),
            self.cw * self.cc,
            self.cfg.seed,
            capture_index,
        );
        Ok(img)
    }

    /// A frame with no light at all: black offset plus read noise, quantised (no dark current).
    pub fn capture_dark(&self, exposure_us: f64, capture_index: u64) -> Result<Image, SimError> {
        self.check_exposure(exposure_us, capture_index)?;
        let mut img = Image::zeros(self.cw, self.ch, self.cc)?;
        self.sensor.expose(
            img.data_mut(),
            self.cw * self.cc,
            self.cfg.seed,
            capture_index,
        );
        Ok(img)
    }

    /// The injected fault of capture `capture_index`: one uniform `u` from stream
    /// `(seed, Fault, capture_index)`; `u < p_drop` → Drop, `u < p_drop + p_stale` → Stale
    /// (except capture 0, which has no previous buffer), `u < p_drop + p_stale + p_late` →
    /// Late, else None.
    pub fn fault_for(&self, capture_index: u64) -> Fault {
        let f = &self.cfg.faults;
        if f.drop_probability <= 0.0 && f.stale_probability <= 0.0 && f.late_probability <= 0.0 {
            return Fault::None;
        }
        let u = Rng::for_stream(self.cfg.seed, Stream::Fault, capture_index, 0).next_f64();
        let stale_to = f.drop_probability + f.stale_probability;
        if u < f.drop_probability {
            Fault::Drop
        } else if u < stale_to {
            // Capture 0 has no previous buffer to deliver again.
            if capture_index > 0 {
                Fault::Stale
            } else {
                Fault::None
            }
        } else if u < stale_to + f.late_probability {
            Fault::Late
        } else {
            Fault::None
        }
    }

    fn check_exposure(&self, exposure_us: f64, capture_index: u64) -> Result<(), SimError> {
        if !exposure_us.is_finite() || exposure_us <= 0.0 || exposure_us > 1e8 {
            return Err(SimError::Exposure {
                capture_index,
                value: exposure_us,
            });
        }
        Ok(())
    }

    /// Projector emission on the subject grid: LUT, then projector blur (zero outside the frame).
    fn emission(&self, drive: &[u8], what: &str) -> Result<Vec<f32>, SimError> {
        let expected = self.pw * self.ph;
        if drive.len() != expected {
            return Err(SimError::DriveSize {
                what: what.to_string(),
                width: self.cfg.projector.width,
                height: self.cfg.projector.height,
                expected,
                got: drive.len(),
            });
        }
        let mut e = vec![0f32; expected];
        e.par_chunks_mut(self.pw)
            .zip(drive.par_chunks(self.pw))
            .for_each(|(o, d)| {
                for (o, &v) in o.iter_mut().zip(d) {
                    *o = self.emission_lut[v as usize];
                }
            });
        blur_plane(&mut e, self.pw, self.ph, &self.proj_kernel, Edge::Zero);
        Ok(e)
    }

    /// `out = Σ_g w_g·(K_g ∗ input)` over a channel's kernel groups.
    fn convolve_groups(
        &self,
        groups: &[KernelGroup],
        input: &[f32],
        out: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        match groups {
            [KernelGroup {
                kernel,
                weights: None,
            }] => self.transport.convolve(*kernel, input, out),
            _ => {
                out.iter_mut().for_each(|v| *v = 0.0);
                scratch.resize(out.len(), 0.0);
                for g in groups {
                    self.transport.convolve(g.kernel, input, scratch);
                    match &g.weights {
                        Some(w) => out
                            .par_iter_mut()
                            .zip(scratch.par_iter().zip(w.par_iter()))
                            .for_each(|(o, (&v, &w))| *o += w * v),
                        None => out
                            .par_iter_mut()
                            .zip(scratch.par_iter())
                            .for_each(|(o, &v)| *o += v),
                    }
                }
            }
        }
    }

    /// Subject radiance of the chosen paths, one padded plane per scene channel.
    fn subject_radiance(&self, emission: &[f32], paths: Paths) -> Vec<Vec<f32>> {
        let (pw, ph) = (self.pw, self.ph);
        let ppw = pw + 2 * PAD;
        let mut planes = Vec::with_capacity(3);
        let mut input = vec![0f32; pw * ph];
        let mut conv = vec![0f32; pw * ph];
        let mut scratch = Vec::new();
        // Direct spread: `s·(Kd ∗ (s·gain·E))` replaces ρd·gain·E in `conv_d`.
        let mut conv_d = match &self.direct_sqrt {
            Some(_) if paths != Paths::Global => vec![0f32; pw * ph],
            _ => Vec::new(),
        };
        for c in 0..3 {
            let gain = self.cfg.projector.colour_gain_rgb[c] as f32;
            let (rho, t) = (&self.scene.direct[c], &self.scene.t[c]);
            if paths != Paths::Direct {
                input
                    .par_iter_mut()
                    .zip(t.par_iter().zip(emission.par_iter()))
                    .for_each(|(o, (&t, &e))| *o = t * gain * e);
                self.convolve_groups(&self.indirect_groups[c], &input, &mut conv, &mut scratch);
            }
            // The top layer's light enters and leaves through the local direct reflectance,
            // split as √ρd at both ends like the global term's t: the operator stays symmetric
            // (reciprocal), it is ρd·E again where Kd is a delta, and ρd·(Kd ∗ E) on uniform
            // skin, so a uniformly lit patch still returns ρd + t².
            if let (Some(sq), false) = (&self.direct_sqrt, conv_d.is_empty()) {
                let s = &sq[c];
                input
                    .par_iter_mut()
                    .zip(s.par_iter().zip(emission.par_iter()))
                    .for_each(|(o, (&s, &e))| *o = s * gain * e);
                self.convolve_groups(&self.direct_groups[c], &input, &mut conv_d, &mut scratch);
                conv_d
                    .par_iter_mut()
                    .zip(s.par_iter())
                    .for_each(|(o, &s)| *o *= s);
            }
            let spread = !conv_d.is_empty();
            let mut plane = vec![0f32; self.warp.padded_len()];
            plane[PAD * ppw..(PAD + ph) * ppw]
                .par_chunks_mut(ppw)
                .enumerate()
                .for_each(|(y, row)| {
                    let r = y * pw..(y + 1) * pw;
                    let dst = &mut row[PAD..PAD + pw];
                    let (e, rho, t, k) = (
                        &emission[r.clone()],
                        &rho[r.clone()],
                        &t[r.clone()],
                        &conv[r.clone()],
                    );
                    let kd = if spread { &conv_d[r] } else { &[][..] };
                    for x in 0..pw {
                        let direct = if spread { kd[x] } else { rho[x] * gain * e[x] };
                        let global = t[x] * k[x];
                        dst[x] = match paths {
                            Paths::Both => direct + global,
                            Paths::Direct => direct,
                            Paths::Global => global,
                        };
                    }
                });
            planes.push(plane);
        }
        planes
    }

    /// Camera image of padded subject planes: (mono mix), footprint integration, camera blur,
    /// DN scaling, interleaving.
    fn camera_image(&self, planes: &[Vec<f32>]) -> Result<Image, SimError> {
        let mixed: Vec<Vec<f32>>;
        let refs: Vec<&[f32]> = if self.cc == 1 {
            let w = self.cfg.camera.mono_weights_rgb.map(|v| v as f32);
            let n = self.warp.padded_len();
            let mut m = vec![0f32; n];
            for (c, p) in planes.iter().enumerate().take(3) {
                m.par_iter_mut()
                    .zip(p.par_iter())
                    .for_each(|(o, &v)| *o += w[c] * v);
            }
            mixed = vec![m];
            mixed.iter().map(|v| v.as_slice()).collect()
        } else {
            planes.iter().map(|v| v.as_slice()).collect()
        };
        let mut cam: Vec<Vec<f32>> = vec![Vec::new(); refs.len()];
        self.warp.apply(&refs, &mut cam);
        for plane in cam.iter_mut() {
            blur_plane(plane, self.cw, self.ch, &self.cam_kernel, Edge::Clamp);
        }
        let cc = self.cc;
        let scale: Vec<f32> = self.dn_scale.iter().map(|&s| s as f32).collect();
        let mut data = vec![0f32; self.cw * self.ch * cc];
        data.par_chunks_mut(self.cw * cc)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, px) in row.chunks_mut(cc).enumerate() {
                    for (c, v) in px.iter_mut().enumerate() {
                        let s = cam.get(c).and_then(|p| p.get(y * self.cw + x)).copied();
                        *v = s.unwrap_or(0.0) * scale.get(c).copied().unwrap_or(0.0);
                    }
                }
            });
        Ok(Image::from_vec(self.cw, self.ch, cc, data)?)
    }

    fn render_emission(&self, emission: &[f32], paths: Paths) -> Result<Image, SimError> {
        let planes = self.subject_radiance(emission, paths);
        self.camera_image(&planes)
    }

    fn render_subject(
        &self,
        subject: Subject,
        emission: &[f32],
        paths: Paths,
    ) -> Result<Image, SimError> {
        match subject {
            Subject::Scene => self.render_emission(emission, paths),
            Subject::WhiteTarget { reflectance } => {
                let planes = self.target_radiance(emission, reflectance as f32);
                self.camera_image(&planes)
            }
        }
    }

    /// A purely local diffuser: `ρ·gain_c·E`, one padded plane per scene channel.
    fn target_radiance(&self, emission: &[f32], reflectance: f32) -> Vec<Vec<f32>> {
        let (pw, ph) = (self.pw, self.ph);
        let ppw = pw + 2 * PAD;
        (0..3)
            .map(|c| {
                let g = self.cfg.projector.colour_gain_rgb[c] as f32 * reflectance;
                let mut plane = vec![0f32; self.warp.padded_len()];
                plane[PAD * ppw..(PAD + ph) * ppw]
                    .par_chunks_mut(ppw)
                    .enumerate()
                    .for_each(|(y, row)| {
                        let e = &emission[y * pw..(y + 1) * pw];
                        for (d, &e) in row[PAD..PAD + pw].iter_mut().zip(e) {
                            *d = g * e;
                        }
                    });
                plane
            })
            .collect()
    }

    fn compute_ground_truth(&self) -> Result<GroundTruth, SimError> {
        // Full emission 1 with no black level: a white frame through the projector optics.
        let mut e1 = vec![1f32; self.pw * self.ph];
        blur_plane(&mut e1, self.pw, self.ph, &self.proj_kernel, Edge::Zero);
        let direct = self.render_emission(&e1, Paths::Direct)?;
        let global = self.render_emission(&e1, Paths::Global)?;
        // Background: the footprint-averaged face membership below one half.
        let ppw = self.pw + 2 * PAD;
        let mut face = vec![0f32; self.warp.padded_len()];
        for y in 0..self.ph {
            let src = &self.scene.face[y * self.pw..(y + 1) * self.pw];
            face[(y + PAD) * ppw + PAD..(y + PAD) * ppw + PAD + self.pw].copy_from_slice(src);
        }
        let mut cam = vec![Vec::new()];
        self.warp.apply(&[&face], &mut cam);
        let bg: Vec<bool> = cam[0].iter().map(|&f| f < 0.5).collect();
        let background = Mask::from_vec(self.cw, self.ch, bg).ok_or(SimError::Image(
            ImageError::WrongLength {
                width: self.cw,
                height: self.ch,
                channels: 1,
                expected: self.cw * self.ch,
                got: cam[0].len(),
            },
        ))?;
        Ok(GroundTruth {
            direct,
            global,
            background,
            params: self.truth.params.clone(),
        })
    }
}

#[cfg(test)]
pub(crate) mod tests;
