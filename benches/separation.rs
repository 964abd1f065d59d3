//! Streaming max/min throughput against the machine's single-pass read bandwidth.
//!
//! Every benchmark reads the same frames, so criterion's bytes-per-second figures compare
//! directly: `read-sum` (a rayon sum, one read of every sample: the bandwidth ceiling),
//! `fold-per-frame` (`fold_max_min` once per frame, 5 frame-sizes of traffic per frame),
//! `fold-batch` (`fold_max_min_batch`, k + 4 per k frames), and the `Separator` max-min
//! estimator end to end (new, pushes, finish) with single pushes and with `push_batch`.
//! The target is `separator-push-batch` ≥ 50% of `read-sum`.
//!
//! The size (8 frames of 1024×1024 RGB f32, 96 MiB) keeps a run short; it can fit in a large
//! last-level cache, so absolute numbers may exceed DRAM bandwidth — compare the ratios.
//! Run with `cargo bench --bench separation`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rayon::prelude::*;
use skinrig::image::Image;
use skinrig::separate::{
    fold_max_min, fold_max_min_batch, BlackLevel, EstimatorKind, FrameRole, SeparationSettings,
    Separator,
};

const WIDTH: usize = 1024;
const HEIGHT: usize = 1024;
const CHANNELS: usize = 3;
const FRAMES: usize = 8;
/// Frames per `push_batch` call: what a capture loop would hold.
const BATCH: usize = 4;
const LANES: usize = 16;

/// Deterministic frames with values spread over a camera's range.
fn frames() -> Vec<Image> {
    (0..FRAMES)
        .map(|k| {
            let mut state =
                0x9E37_79B9_7F4A_7C15u64 ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
            let data = (0..WIDTH * HEIGHT * CHANNELS)
                .map(|_| {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    ((state >> 40) as f32) / 16.0
                })
                .collect();
            Image::from_vec(WIDTH, HEIGHT, CHANNELS, data).expect("bench frame shape")
        })
        .collect()
}

/// Sum of every sample, one read each, in 16 independent lanes so that the adds are not the
/// bottleneck: the read-bandwidth reference.
fn read_sum(samples: &[f32]) -> f32 {
    samples
        .par_chunks(1 << 18)
        .map(|chunk| {
            let mut acc = [0.0f32; LANES];
            let mut it = chunk.chunks_exact(LANES);
            for c in &mut it {
                for l in 0..LANES {
                    acc[l] += c[l];
                }
            }
            acc.iter().sum::<f32>() + it.remainder().iter().sum::<f32>()
        })
        .sum()
}

fn settings() -> SeparationSettings {
    SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.02),
        ..SeparationSettings::default()
    }
}

fn separation(c: &mut Criterion) {
    let frames = frames();
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let labels: Vec<String> = (0..FRAMES).map(|k| format!("hf_{k:02}")).collect();
    let n = WIDTH * HEIGHT * CHANNELS;
    let bytes = (FRAMES * n * std::mem::size_of::<f32>()) as u64;

    let mut g = c.benchmark_group("separation");
    g.throughput(Throughput::Bytes(bytes))
        .sample_size(10)
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(3));

    g.bench_function("read-sum", |b| {
        b.iter(|| {
            frames
                .iter()
                .map(|f| read_sum(black_box(f.data())))
                .sum::<f32>()
        })
    });

    let (mut max, mut min) = (vec![f32::NEG_INFINITY; n], vec![f32::INFINITY; n]);
    g.bench_function("fold-per-frame", |b| {
        b.iter(|| {
            for f in &frames {
                fold_max_min(&mut max, &mut min, black_box(f.data()));
            }
        })
    });
    for k in [BATCH, FRAMES] {
        g.bench_with_input(BenchmarkId::new("fold-batch", k), &k, |b, &k| {
            b.iter(|| {
                for chunk in frames.chunks(k) {
                    let refs: Vec<&[f32]> = chunk.iter().map(Image::data).collect();
                    fold_max_min_batch(&mut max, &mut min, black_box(&refs));
                }
            })
        });
    }
    black_box((&max, &min));

    g.bench_function("separator-push", |b| {
        b.iter(|| {
            let mut sep = Separator::new(WIDTH, HEIGHT, CHANNELS, settings()).expect("settings");
            for (f, l) in frames.iter().zip(&labels) {
                sep.push(f, role, l).expect("push");
            }
            sep.finish().expect("finish")
        })
    });
    g.bench_function(BenchmarkId::new("separator-push-batch", BATCH), |b| {
        b.iter(|| {
            let mut sep = Separator::new(WIDTH, HEIGHT, CHANNELS, settings()).expect("settings");
            for (chunk, ls) in frames.chunks(BATCH).zip(labels.chunks(BATCH)) {
                let batch: Vec<(&Image, FrameRole, &str)> = chunk
                    .iter()
                    .zip(ls)
                    .map(|(f, l)| (f, role, l.as_str()))
                    .collect();
                sep.push_batch(&batch).expect("push_batch");
            }
            sep.finish().expect("finish")
        })
    });
    g.finish();
}

criterion_group!(benches, separation);
criterion_main!(benches);
