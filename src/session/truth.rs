//! On the simulated rig: the ground truth beside the session's results, and the separation's
//! error against it.

use std::path::Path;

use super::config::SessionConfig;
use super::error::{io_err, SessionError};
use super::layout::{TRUTH_DIR, TRUTH_FILES, TRUTH_LAYER_FILES};
use super::manifest::{BlockError, Manifest, SimRecord, TruthError};
use crate::image::{Image, Mask};
use crate::io;
use crate::separate::Separation;

/// On the simulated rig: the ground truth written to `truth/`, the separation's error
/// against it and the simulator's record in the manifest.
pub(crate) fn record_truth(
    cfg: &SessionConfig,
    dir: &Path,
    sim: &crate::sim::SimRig,
    sep: &Separation,
    manifest: &mut Manifest,
) -> Result<Option<TruthError>, SessionError> {
    let gt = sim.ground_truth();
    let tdir = dir.join(TRUTH_DIR);
    std::fs::create_dir_all(&tdir).map_err(io_err(&tdir))?;
    let background = gt.background.to_image();
    let split = split_truth(cfg, dir, sim, manifest);
    let (direct, global) = match &split {
        Some((d, g)) => (d, g),
        None => (&gt.direct, &gt.global),
    };
    for (file, image) in TRUTH_FILES.iter().zip([direct, global, &background]) {
        io::write_exr(&dir.join(file), image, cfg.export.exr_compression)?;
    }
    let mut truth_files: Vec<String> = TRUTH_FILES.iter().map(|f| f.to_string()).collect();
    if split.is_some() {
        for (file, image) in TRUTH_LAYER_FILES.iter().zip([&gt.direct, &gt.global]) {
            io::write_exr(&dir.join(file), image, cfg.export.exr_compression)?;
            truth_files.push(file.to_string());
        }
    }
    // The finest pattern period on the subject sets how much global light leaks into direct.
    let finest_mm = manifest
        .patterns
        .iter()
        .flat_map(|p| [p.period_x_mm, p.period_y_mm])
        .flatten()
        .fold(f64::INFINITY, f64::min);
    let (cw, ch, _) = sim.camera_shape();
    let block_px = gt
        .params
        .mm_per_camera_px_at(cw as f64 / 2.0, ch as f64 / 2.0, (1.0, 0.0))
        .map(|mm| (finest_mm / mm).round())
        .filter(|b| b.is_finite() && *b >= 2.0)
        .map(|b| b as usize);
    let err = truth_error_of(sep, direct, global, &gt.background, block_px);
    let kernel_mtf_at_pattern_rgb = finest_mm
        .is_finite()
        .then(|| crate::sim::SceneChannel::ALL.map(|ch| sim.kernel_mtf(ch, 1.0 / finest_mm)));
    let spread = gt
        .params
        .two_layer
        .as_ref()
        .is_some_and(|t| t.iter().all(|t| t.direct_spread));
    let direct_kernel_mtf_at_pattern_rgb = (spread && finest_mm.is_finite()).then(|| {
        crate::sim::SceneChannel::ALL.map(|ch| sim.direct_kernel_mtf(ch, 1.0 / finest_mm))
    });
    manifest.sim = Some(SimRecord {
        kernel_mtf_at_pattern_rgb,
        direct_kernel_mtf_at_pattern_rgb,
        truth_files,
        truth: serde_json::to_value(&gt.params).map_err(|e| SessionError::Manifest {
            dir: dir.to_path_buf(),
            message: e.to_string(),
        })?,
        error: err,
    });
    Ok(err)
}

/// On two-layer skin, the truth as this session's separation can split it: per medium and
/// channel, the share of the medium's light the refinement's split model (the pattern's kind,
/// period and shifts, blurred by the first region's line spread function) calls direct. `None`
/// without two-layer skin or without a modelled split (the truth is then the layers' light).
fn split_truth(
    cfg: &SessionConfig,
    dir: &Path,
    sim: &crate::sim::SimRig,
    manifest: &Manifest,
) -> Option<(Image, Image)> {
    let params = &sim.ground_truth().params;
    let media: Vec<Vec<crate::sim::TwoLayerTruth>> = match &params.two_layer_media {
        Some(m) => m.iter().map(|m| m.channels.clone()).collect(),
        None => vec![params.two_layer.clone()?],
    };
    let plan = super::fit_step::SplitPlan::new(&cfg.fit, &manifest.patterns).ok()?;
    let region = manifest
        .measurement
        .as_ref()
        .and_then(|m| m.regions.first());
    let inputs = plan
        .inputs(
            dir,
            &cfg.fit,
            region.and_then(|r| r.line_spread.as_ref()),
            region
                .and_then(|r| r.profile.as_ref())
                .map(|p| p.line_width_mm),
            &[],
        )
        .ok()?;
    let mut shares = Vec::with_capacity(media.len());
    for channels in &media {
        let mut share = [0.0; 3];
        for (c, t) in channels.iter().enumerate().take(3) {
            let resp = inputs.get(c)?.response.as_ref()?;
            let s = super::fit_step::truth_split(t, resp)?;
            share[c] = s.r_direct / (t.direct_reflectance + t.indirect_reflectance);
        }
        shares.push(share);
    }
    sim.split_ground_truth(&shares).ok()
}

/// Relative RMSE and bias of direct and global against ground truth, over pixels that are
/// foreground in the truth, not masked as background by the separation, and unsaturated.
pub fn truth_error_of(
    sep: &Separation,
    gt_direct: &Image,
    gt_global: &Image,
    gt_background: &Mask,
    block_px: Option<usize>,
) -> Option<TruthError> {
    if sep.direct.shape() != gt_direct.shape() || sep.global.shape() != gt_global.shape() {
        return None;
    }
    let c = gt_direct.channels();
    let (mut dd, mut dg, mut nd, mut ng, mut bd, mut bg) = (0.0f64, 0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut sd, mut sg) = (0.0f64, 0.0f64);
    let mut pixels = 0usize;
    let skip = |p: usize| {
        gt_background.data().get(p).copied().unwrap_or(true)
            || sep.qa.background.data().get(p).copied().unwrap_or(true)
            || sep.qa.saturation.data().get(p).copied().unwrap_or(true)
    };
    for p in 0..gt_direct.pixel_count() {
        if skip(p) {
            continue;
        }
        pixels += 1;
        for ch in 0..c {
            let i = p * c + ch;
            let (ed, td) = (
                f64::from(sep.direct.data()[i]),
                f64::from(gt_direct.data()[i]),
            );
            let (eg, tg) = (
                f64::from(sep.global.data()[i]),
                f64::from(gt_global.data()[i]),
            );
            dd += (ed - td).powi(2);
            dg += (eg - tg).powi(2);
            nd += td * td;
            ng += tg * tg;
            bd += ed - td;
            bg += eg - tg;
            sd += td;
            sg += tg;
        }
    }
    if pixels == 0 || nd <= 0.0 || ng <= 0.0 {
        return None;
    }
    Some(TruthError {
        direct_rel_rmse: (dd / nd).sqrt(),
        global_rel_rmse: (dg / ng).sqrt(),
        direct_rel_bias: bd / sd,
        global_rel_bias: bg / sg,
        pixels,
        blocks: block_px.and_then(|b| block_error(sep, gt_direct, gt_global, &skip, b)),
    })
}

/// [`BlockError`] over `b`×`b` blocks; `skip` says which pixels do not count.
fn block_error(
    sep: &Separation,
    gt_direct: &Image,
    gt_global: &Image,
    skip: &dyn Fn(usize) -> bool,
    b: usize,
) -> Option<BlockError> {
    let (w, h, c) = gt_direct.shape();
    let (mut dd, mut dg, mut nd, mut ng) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut blocks = 0usize;
    let mut sums = vec![0.0f64; 4 * c];
    for by in 0..h / b {
        for bx in 0..w / b {
            sums.iter_mut().for_each(|v| *v = 0.0);
            let mut n = 0usize;
            for y in by * b..(by + 1) * b {
                for x in bx * b..(bx + 1) * b {
                    let p = y * w + x;
                    if skip(p) {
                        continue;
                    }
                    n += 1;
                    for k in 0..c {
                        let i = p * c + k;
                        sums[4 * k] += f64::from(sep.direct.data()[i]);
                        sums[4 * k + 1] += f64::from(gt_direct.data()[i]);
                        sums[4 * k + 2] += f64::from(sep.global.data()[i]);
                        sums[4 * k + 3] += f64::from(gt_global.data()[i]);
                    }
                }
            }
            // A block mostly outside the compared pixels would weigh its few pixels' noise.
            if 2 * n < b * b {
                continue;
            }
            blocks += 1;
            for s in sums.chunks_exact(4) {
                let [ed, td, eg, tg] = [s[0], s[1], s[2], s[3]].map(|v| v / n as f64);
                dd += (ed - td).powi(2);
                dg += (eg - tg).powi(2);
                nd += td * td;
                ng += tg * tg;
            }
        }
    }
    (blocks > 0 && nd > 0.0 && ng > 0.0).then(|| BlockError {
        block_px: b,
        direct_rel_rmse: (dd / nd).sqrt(),
        global_rel_rmse: (dg / ng).sqrt(),
        blocks,
    })
}
