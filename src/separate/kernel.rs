//! The streaming kernels: per-element max/min folds and the foreground spans they run over.
//!
//! Max and min use `if v > m { v } else { m }` rather than `f32::max`: with the frame value as
//! the left operand this is exactly x86 `maxps`/`minps` (and AArch64 `fmax`-free compares plus
//! a select), so LLVM emits one SIMD instruction per 4–16 lanes. `f32::max` has to treat NaN
//! specially and costs extra compares and blends; NaN is caught by a separate check instead.

use rayon::prelude::*;

/// Inputs smaller than this many samples are folded on the calling thread: splitting them
/// costs more than it gains.
const PARALLEL_MIN_SAMPLES: usize = 1 << 16;

/// Samples per parallel task in [`fold_max_min`]: large enough to amortise scheduling, small
/// enough to balance 16+ cores on a 2048×2048 RGB frame.
const PARALLEL_CHUNK_SAMPLES: usize = 1 << 17;

/// Samples per tile in [`fold_max_min_batch`]: the max and min tiles (2 × 16 KiB) stay in L1/L2
/// while every frame of the batch streams past them.
const BATCH_TILE_SAMPLES: usize = 4096;

/// Lanes of the checked kernel's NaN accumulator (one AVX-512 register, two AVX2 ones).
const LANES: usize = 16;

/// Folds one frame into running per-sample maxima and minima: `max[i] = max(max[i], frame[i])`,
/// `min[i] = min(min[i], frame[i])`. Reads each sample once; large inputs are split over rayon's
/// threads. Only the common prefix of the three slices is folded. NaN samples are ignored (the
/// separator rejects them before they reach this point).
pub fn fold_max_min(max: &mut [f32], min: &mut [f32], frame: &[f32]) {
    let n = max.len().min(min.len()).min(frame.len());
    let (max, min, frame) = (&mut max[..n], &mut min[..n], &frame[..n]);
    if n < PARALLEL_MIN_SAMPLES {
        fold_serial(max, min, frame);
        return;
    }
    max.par_chunks_mut(PARALLEL_CHUNK_SAMPLES)
        .zip(min.par_chunks_mut(PARALLEL_CHUNK_SAMPLES))
        .zip(frame.par_chunks(PARALLEL_CHUNK_SAMPLES))
        .for_each(|((mx, mn), f)| fold_serial(mx, mn, f));
}

/// Folds several frames at once, tile by tile, so that the running max/min are read and written
/// once per batch instead of once per frame. Memory traffic per batch of k frames is k frame
/// reads plus 4 state passes, against 5k for k calls of [`fold_max_min`]: use it when frames
/// arrive in groups. Frames shorter than the state are folded over their own length.
pub fn fold_max_min_batch(max: &mut [f32], min: &mut [f32], frames: &[&[f32]]) {
    let n = max.len().min(min.len());
    let (max, min) = (&mut max[..n], &mut min[..n]);
    let tile = |(t, (mx, mn)): (usize, (&mut [f32], &mut [f32]))| {
        let start = t * BATCH_TILE_SAMPLES;
        for f in frames {
            let end = (start + mx.len()).min(f.len());
            if let Some(ft) = f.get(start..end) {
                let k = ft.len();
                fold_serial(&mut mx[..k], &mut mn[..k], ft);
            }
        }
    };
    if n < PARALLEL_MIN_SAMPLES {
        max.chunks_mut(BATCH_TILE_SAMPLES)
            .zip(min.chunks_mut(BATCH_TILE_SAMPLES))
            .enumerate()
            .for_each(tile);
    } else {
        max.par_chunks_mut(BATCH_TILE_SAMPLES)
            .zip(min.par_chunks_mut(BATCH_TILE_SAMPLES))
            .enumerate()
            .with_min_len(PARALLEL_CHUNK_SAMPLES / BATCH_TILE_SAMPLES)
            .for_each(tile);
    }
}

/// The single-threaded fold; kept free of bounds checks and branches so that it vectorises.
#[inline]
fn fold_serial(max: &mut [f32], min: &mut [f32], frame: &[f32]) {
    for ((mx, mn), &v) in max.iter_mut().zip(min.iter_mut()).zip(frame) {
        *mx = if v > *mx { v } else { *mx };
        *mn = if v < *mn { v } else { *mn };
    }
}

/// [`fold_serial`] that also reports whether every sample was finite, in the same pass:
/// `v · 0` is ±0 for finite v and NaN for NaN and ±∞, and NaN survives the lane sums. The
/// lane-array form lets LLVM keep the sums in vector registers.
#[inline(always)]
pub(crate) fn fold_checked(max: &mut [f32], min: &mut [f32], frame: &[f32]) -> bool {
    let n = max.len().min(min.len()).min(frame.len());
    let (max, min, frame) = (&mut max[..n], &mut min[..n], &frame[..n]);
    let mut acc = [0.0f32; LANES];
    let mut mx_it = max.chunks_exact_mut(LANES);
    let mut mn_it = min.chunks_exact_mut(LANES);
    let mut f_it = frame.chunks_exact(LANES);
    for ((mx, mn), f) in (&mut mx_it).zip(&mut mn_it).zip(&mut f_it) {
        for l in 0..LANES {
            let v = f[l];
            mx[l] = if v > mx[l] { v } else { mx[l] };
            mn[l] = if v < mn[l] { v } else { mn[l] };
            acc[l] += v * 0.0;
        }
    }
    let (rmx, rmn, rf) = (
        mx_it.into_remainder(),
        mn_it.into_remainder(),
        f_it.remainder(),
    );
    let mut tail = 0.0f32;
    for ((mx, mn), &v) in rmx.iter_mut().zip(rmn.iter_mut()).zip(rf) {
        *mx = if v > *mx { v } else { *mx };
        *mn = if v < *mn { v } else { *mn };
        tail += v * 0.0;
    }
    acc.iter().sum::<f32>() + tail == 0.0
}

/// [`fold_checked_tiles_portable`], compiled for AVX2 where the CPU has it (x86_64; checked at
/// run time, a cached load), else as built. The hot loops are written as plain lane arrays for
/// the baseline target (SSE2 on x86_64), where 16 lanes of max, min and finiteness sum take
/// more than the 16 XMM registers: the compiled loop spills and copies registers, and with two
/// threads on a 2-core machine it is bound by instructions, not memory (`perf annotate` of
/// `skinrig bench throughput`). The AVX2 build holds 16 lanes in two YMM registers with
/// three-operand instructions. Same operations in the same order, so bit-identical results.
#[inline]
pub(crate) fn fold_checked_tiles(
    max: &mut [f32],
    min: &mut [f32],
    frames: &[&[f32]],
    finite: &mut [bool],
    init: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the function's only requirement is that the CPU supports AVX2, which was
        // checked just above; its body is safe code.
        unsafe { fold_checked_tiles_avx2(max, min, frames, finite, init) };
        return;
    }
    fold_checked_tiles_portable(max, min, frames, finite, init);
}

/// [`fold_checked_tiles_portable`] with AVX2 code generation (its callees are inlined).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn fold_checked_tiles_avx2(
    max: &mut [f32],
    min: &mut [f32],
    frames: &[&[f32]],
    finite: &mut [bool],
    init: bool,
) {
    fold_checked_tiles_portable(max, min, frames, finite, init);
}

/// [`fold_checked`] over several frames, tile by tile: each tile of the running max/min stays in
/// L1 while every frame's matching tile streams past it, so the state is read and written once
/// per batch and each frame sample is read once. `finite[j]` is cleared when frame j has a
/// non-finite sample in the folded range. Per sample, frames are folded in slice order, so the
/// result is bit-identical to folding the frames one after another (signed zeros included).
///
/// With `init` the state holds nothing yet: each tile starts as a copy of the first frame's
/// tile, which is what folding that frame into −∞/+∞ would give, bit for bit (`v > −∞` for
/// every non-NaN v, and a NaN is reported anyway) — without reading the state or first
/// filling it, two frame-sizes of memory traffic saved. The registers then start from the
/// first frame's samples directly, so the state is only written, once.
#[inline(always)]
fn fold_checked_tiles_portable(
    max: &mut [f32],
    min: &mut [f32],
    frames: &[&[f32]],
    finite: &mut [bool],
    init: bool,
) {
    let n = max.len().min(min.len());
    let (max, min) = (&mut max[..n], &mut min[..n]);
    for (t, (mx, mn)) in max
        .chunks_mut(BATCH_TILE_SAMPLES)
        .zip(min.chunks_mut(BATCH_TILE_SAMPLES))
        .enumerate()
    {
        let start = t * BATCH_TILE_SAMPLES;
        let tile: Option<Vec<&[f32]>> = frames
            .iter()
            .map(|f| f.get(start..start + mx.len()))
            .collect();
        if let Some(tile) = tile.as_ref().filter(|t| !t.is_empty()) {
            if !fold_tile_registers(mx, mn, tile, init) {
                // Error path only: say which frames hold the non-finite samples.
                for (ft, ok) in tile.iter().zip(finite.iter_mut()) {
                    *ok &= all_finite(ft);
                }
            }
            continue;
        }
        if init {
            let first = frames.first().and_then(|f| f.get(start..start + mx.len()));
            if let Some(ft) = first {
                mx.copy_from_slice(ft);
                mn.copy_from_slice(ft);
            } else {
                mx.fill(f32::NEG_INFINITY);
                mn.fill(f32::INFINITY);
            }
        }
        // No frames, or a frame shorter than the state (not reachable from the separator).
        if tile.is_none() {
            for (f, ok) in frames.iter().zip(finite.iter_mut()) {
                let end = (start + mx.len()).min(f.len());
                if let Some(ft) = f.get(start..end) {
                    *ok &= fold_checked(mx, mn, ft);
                }
            }
        }
    }
}

/// Folds the equal-length `frames` into `max`/`min`, [`LANES`] samples at a time with the
/// running max and min held in registers across all frames: per sample and frame one load,
/// one max, one min and the finiteness accumulation — no state loads or stores, which bound
/// the speed once the data is in cache. Frames are folded in order per sample (bit-identical
/// to one-by-one folds). Returns whether every sample was finite.
///
/// With `init` the state is not read: each block's registers start as the first frame's
/// samples (folding that frame into them again changes no bit: `v > v` is false), which is
/// what folding it into −∞/+∞ gives. `frames` must then be non-empty and as long as the state.
#[inline(always)]
fn fold_tile_registers(max: &mut [f32], min: &mut [f32], frames: &[&[f32]], init: bool) -> bool {
    let n = max.len().min(min.len());
    let first = if init { frames.first() } else { None };
    let mut acc = [0.0f32; LANES];
    let blocks = n / LANES;
    for b in 0..blocks {
        let r = b * LANES..(b + 1) * LANES;
        let (Some(mxs), Some(mns)) = (max.get_mut(r.clone()), min.get_mut(r.clone())) else {
            break;
        };
        let mut mx = [0.0f32; LANES];
        let mut mn = [0.0f32; LANES];
        match first.and_then(|f| f.get(r.clone())) {
            Some(f0) => {
                mx.copy_from_slice(f0);
                mn.copy_from_slice(f0);
            }
            None => {
                mx.copy_from_slice(mxs);
                mn.copy_from_slice(mns);
            }
        }
        for f in frames {
            let Some(v) = f.get(r.clone()) else { continue };
            let v: &[f32; LANES] = match v.try_into() {
                Ok(v) => v,
                Err(_) => continue,
            };
            for l in 0..LANES {
                mx[l] = if v[l] > mx[l] { v[l] } else { mx[l] };
                mn[l] = if v[l] < mn[l] { v[l] } else { mn[l] };
                acc[l] += v[l] * 0.0;
            }
        }
        mxs.copy_from_slice(&mx);
        mns.copy_from_slice(&mn);
    }
    let mut ok = acc.iter().sum::<f32>() == 0.0;
    let tail = blocks * LANES;
    if let (Some(mxt), Some(mnt)) = (max.get_mut(tail..n), min.get_mut(tail..n)) {
        if let Some(f0) = first.and_then(|f| f.get(tail..n)) {
            mxt.copy_from_slice(f0);
            mnt.copy_from_slice(f0);
        }
        for f in frames {
            if let Some(ft) = f.get(tail..n) {
                ok &= fold_checked(mxt, mnt, ft);
            }
        }
    }
    ok
}

/// Whether every sample is finite and within ±[`MAX_ABS_SAMPLE`], vectorised like
/// [`fold_checked`].
#[inline(always)]
pub(crate) fn all_finite(samples: &[f32]) -> bool {
    let mut acc = [0.0f32; LANES];
    let mut big = [0.0f32; LANES];
    let mut it = samples.chunks_exact(LANES);
    for f in &mut it {
        for l in 0..LANES {
            acc[l] += f[l] * 0.0;
            big[l] = big[l].max(f[l].abs());
        }
    }
    let rest = it.remainder();
    let tail: f32 = rest.iter().map(|v| v * 0.0).sum();
    let tail_big = rest.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    acc.iter().sum::<f32>() + tail == 0.0
        && big.iter().fold(tail_big, |m, &v| m.max(v)) <= MAX_ABS_SAMPLE
}

/// Largest magnitude a sample may have: far above any camera count (2³²) or radiance, and far
/// enough below f32::MAX (3.4·10³⁸) that sums and differences of frames stay finite. A larger
/// sample is a corrupt file, refused like a NaN.
pub const MAX_ABS_SAMPLE: f32 = 1e12;

/// Largest sample (NaN ignored), vectorised; −∞ for an empty slice.
#[inline]
pub(crate) fn max_sample(samples: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut it = samples.chunks_exact(LANES);
    for f in &mut it {
        for l in 0..LANES {
            acc[l] = if f[l] > acc[l] { f[l] } else { acc[l] };
        }
    }
    let mut m = it
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
    for a in acc {
        m = if a > m { a } else { m };
    }
    m
}

/// Per-row runs of pixels that still need work (not background). Folding span by span keeps
/// the inner loop a plain contiguous slice loop, so masked-out pixels cost nothing and the
/// foreground still vectorises.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Spans {
    /// `rows[y]` = half-open pixel ranges `[x0, x1)` of row y, in increasing order.
    rows: Vec<Vec<(usize, usize)>>,
}

impl Spans {
    /// Every pixel active.
    pub(crate) fn full(width: usize, height: usize) -> Self {
        Self {
            rows: vec![vec![(0, width)]; height],
        }
    }

    /// Active where `skip` is false (`skip` is row-major, one flag per pixel).
    pub(crate) fn from_skip(width: usize, height: usize, skip: &[bool]) -> Self {
        let rows = (0..height)
            .map(|y| {
                let row = skip.get(y * width..(y + 1) * width).unwrap_or(&[]);
                let mut spans = Vec::new();
                let mut start = None;
                for (x, &s) in row.iter().enumerate() {
                    match (s, start) {
                        (false, None) => start = Some(x),
                        (true, Some(x0)) => {
                            spans.push((x0, x));
                            start = None;
                        }
                        _ => {}
                    }
                }
                if let Some(x0) = start {
                    spans.push((x0, row.len()));
                }
                spans
            })
            .collect();
        Self { rows }
    }

    /// The spans of row `y` (empty beyond the last row).
    pub(crate) fn row(&self, y: usize) -> &[(usize, usize)] {
        self.rows.get(y).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Number of active pixels.
    pub(crate) fn active_pixels(&self) -> usize {
        self.rows.iter().flatten().map(|(a, b)| b - a).sum()
    }
}

/// Rows per parallel task for rows of `row_len` samples: about 256 Ki samples (1 MiB of f32)
/// per task.
pub(crate) fn rows_per_task(row_len: usize) -> usize {
    ((1usize << 18) / row_len.max(1)).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reference(max: &[f32], min: &[f32], frames: &[Vec<f32>]) -> (Vec<f32>, Vec<f32>) {
        let mut mx = max.to_vec();
        let mut mn = min.to_vec();
        for f in frames {
            for i in 0..mx.len() {
                mx[i] = mx[i].max(f[i]);
                mn[i] = mn[i].min(f[i]);
            }
        }
        (mx, mn)
    }

    proptest! {
        #[test]
        fn folds_match_scalar_reference(
            frames in prop::collection::vec(prop::collection::vec(-1e6f32..1e6, 37), 1..6)
        ) {
            let init_max = vec![f32::NEG_INFINITY; 37];
            let init_min = vec![f32::INFINITY; 37];
            let (rmx, rmn) = reference(&init_max, &init_min, &frames);

            let (mut mx, mut mn) = (init_max.clone(), init_min.clone());
            for f in &frames { fold_max_min(&mut mx, &mut mn, f); }
            prop_assert_eq!(&mx, &rmx);
            prop_assert_eq!(&mn, &rmn);

            let (mut mx, mut mn) = (init_max.clone(), init_min.clone());
            for f in &frames { prop_assert!(fold_checked(&mut mx, &mut mn, f)); }
            prop_assert_eq!(&mx, &rmx);
            prop_assert_eq!(&mn, &rmn);

            let (mut mx, mut mn) = (init_max, init_min);
            let refs: Vec<&[f32]> = frames.iter().map(Vec::as_slice).collect();
            fold_max_min_batch(&mut mx, &mut mn, &refs);
            prop_assert_eq!(&mx, &rmx);
            prop_assert_eq!(&mn, &rmn);
        }
    }

    #[test]
    fn large_parallel_folds_match_reference() {
        let n = PARALLEL_MIN_SAMPLES * 3 + 17;
        let frames: Vec<Vec<f32>> = (0..3)
            .map(|k| {
                (0..n)
                    .map(|i| ((i * 7919 + k * 104729) % 1000) as f32)
                    .collect()
            })
            .collect();
        let (rmx, rmn) = reference(&vec![-1.0; n], &vec![2000.0; n], &frames);
        let (mut mx, mut mn) = (vec![-1.0; n], vec![2000.0; n]);
        for f in &frames {
            fold_max_min(&mut mx, &mut mn, f);
        }
        assert_eq!(mx, rmx);
        assert_eq!(mn, rmn);
        let (mut mx, mut mn) = (vec![-1.0; n], vec![2000.0; n]);
        let refs: Vec<&[f32]> = frames.iter().map(Vec::as_slice).collect();
        fold_max_min_batch(&mut mx, &mut mn, &refs);
        assert_eq!(mx, rmx);
        assert_eq!(mn, rmn);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

        /// The tiled batch fold, starting empty (`init`) or from a state, is bit-identical to
        /// frame-by-frame folds from −∞/+∞ over several tiles, and flags exactly the frames
        /// with a non-finite sample.
        #[test]
        fn tiled_batch_fold_matches_frame_by_frame(
            len in 1usize..(3 * BATCH_TILE_SAMPLES + 40),
            k in 1usize..6,
            split in 0usize..6,
            seed in any::<u64>(),
            bad in prop::option::of((0usize..6, any::<prop::sample::Index>())),
        ) {
            let mut s = seed | 1;
            let frames: Vec<Vec<f32>> = (0..k).map(|j| (0..len).map(|_| {
                s ^= s << 13; s ^= s >> 7; s ^= s << 17;
                // Few distinct values, zeros of both signs: ties decide which bits win.
                [0.0f32, -0.0, 1.5, -2.0, 7.0][(s % 5) as usize] * (j as f32 + 1.0)
            }).collect()).collect();
            let mut frames = frames;
            if let Some((j, at)) = bad {
                if j < k { frames[j][at.index(len)] = f32::NAN; }
            }
            let (mut rmx, mut rmn) = (vec![f32::NEG_INFINITY; len], vec![f32::INFINITY; len]);
            let mut rok = vec![true; k];
            for (f, ok) in frames.iter().zip(&mut rok) {
                *ok = fold_checked(&mut rmx, &mut rmn, f);
            }
            let refs: Vec<&[f32]> = frames.iter().map(Vec::as_slice).collect();
            let split = split.min(k);
            let (mut mx, mut mn) = (vec![0.0; len], vec![0.0; len]);
            let mut ok = vec![true; k];
            if split > 0 {
                fold_checked_tiles(&mut mx, &mut mn, &refs[..split], &mut ok[..split], true);
                fold_checked_tiles(&mut mx, &mut mn, &refs[split..], &mut ok[split..], false);
            } else {
                mx.fill(f32::NEG_INFINITY);
                mn.fill(f32::INFINITY);
                fold_checked_tiles(&mut mx, &mut mn, &refs, &mut ok, false);
            }
            prop_assert_eq!(&ok, &rok);
            let b = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            if rok.iter().all(|o| *o) {
                prop_assert_eq!(b(&mx), b(&rmx));
                prop_assert_eq!(b(&mn), b(&rmn));
            }
            // The build for the baseline target agrees bit for bit with the dispatched one
            // (AVX2 on most x86_64 machines), flags included.
            let (mut px, mut pn) = (vec![0.0; len], vec![0.0; len]);
            let mut pok = vec![true; k];
            if split > 0 {
                fold_checked_tiles_portable(&mut px, &mut pn, &refs[..split], &mut pok[..split], true);
                fold_checked_tiles_portable(&mut px, &mut pn, &refs[split..], &mut pok[split..], false);
            } else {
                px.fill(f32::NEG_INFINITY);
                pn.fill(f32::INFINITY);
                fold_checked_tiles_portable(&mut px, &mut pn, &refs, &mut pok, false);
            }
            prop_assert_eq!(&pok, &ok);
            if rok.iter().all(|o| *o) {
                prop_assert_eq!(b(&px), b(&mx));
                prop_assert_eq!(b(&pn), b(&mn));
            }
        }
    }

    #[test]
    fn checks_catch_every_non_finite_position() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for pos in [0usize, 5, 15, 16, 31, 40] {
                let mut f = vec![1.0f32; 41];
                f[pos] = bad;
                let (mut mx, mut mn) = (vec![0.0; 41], vec![0.0; 41]);
                assert!(!fold_checked(&mut mx, &mut mn, &f), "{bad} at {pos}");
                assert!(!all_finite(&f), "{bad} at {pos}");
            }
        }
        assert!(all_finite(&[1.0; 33]));
        assert!(all_finite(&[MAX_ABS_SAMPLE, -MAX_ABS_SAMPLE]));
        assert!(!all_finite(&[f32::MAX, 1.0]));
        assert!(!all_finite(
            &[1.0; 33]
                .iter()
                .chain(&[-3e38])
                .copied()
                .collect::<Vec<_>>()
        ));
    }

    #[test]
    fn max_sample_finds_the_largest() {
        let mut v: Vec<f32> = (0..50).map(|i| i as f32 * 0.5).collect();
        v[17] = 99.0;
        assert_eq!(max_sample(&v), 99.0);
        assert_eq!(max_sample(&v[..3]), 1.0);
        assert_eq!(max_sample(&[]), f32::NEG_INFINITY);
    }

    #[test]
    fn spans_cover_exactly_the_unskipped_pixels() {
        let skip = [
            true, false, false, true, false, //
            false, false, false, false, false, //
            true, true, true, true, true,
        ];
        let s = Spans::from_skip(5, 3, &skip);
        assert_eq!(s.row(0), &[(1, 3), (4, 5)]);
        assert_eq!(s.row(1), &[(0, 5)]);
        assert!(s.row(2).is_empty());
        assert!(s.row(3).is_empty());
        assert_eq!(s.active_pixels(), skip.iter().filter(|b| !**b).count());
        assert_eq!(Spans::full(4, 2).active_pixels(), 8);
    }
}
