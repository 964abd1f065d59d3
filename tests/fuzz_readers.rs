//! Fuzzing every reader of user files with proptest over bytes: EXR, PNG and TIFF images, the
//! CSV profile, the TOML session config (parsed, validated and checked as `skinrig config FILE`
//! does) and the pattern-set TOML.
//!
//! Each target feeds two kinds of input: arbitrary bytes, and a valid file (written by the
//! project's own writers, or shipped with it) with a few structure-aware mutations: bit flips,
//! inserted, deleted and overwritten bytes, truncation, and splices of hostile tokens (huge and
//! tiny numbers, NaN, byte order marks, very long lines, deep TOML nesting, header fields that
//! declare huge sizes). Every case must
//! - not panic (the reader runs on its own thread; a panic is a failing case),
//! - finish within [`CASE_DEADLINE`] (a hang is a failing case),
//! - return either a value or a typed error whose message is non-empty and ends in text, not in
//!   an empty cause,
//! - allocate no single block, and hold no more live memory on its thread, than
//!   [`ALLOC_LIMIT`]: with a pixel budget of [`PIXEL_BUDGET`] pixels an image header declaring a
//!   huge size must be refused before anything is allocated for it (for TIFF, whose decoder
//!   parses its first IFD under the `tiff` crate's own limits, that IFD is checked first:
//!   `src/io/tiff_header.rs`).
//!
//! The case counts (300 per image target, 2000 per text target, 600 for arbitrary bytes) keep
//! this file under a minute in a debug build on two cores; set `SKINRIG_FUZZ_CASES=N` to run N
//! cases per target (e.g. 20000 in a release build for a night's run). A failing
//! case is shrunk by proptest and its seed kept in `tests/fuzz_readers.proptest-regressions`
//! (one there is a TIFF whose tag declared enough values to reserve 197 MB while its header was
//! parsed: [`tiff_tag_declaring_millions_of_values_reserves_nothing`]).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::sample::Index;

use skinrig::fit::Profile;
use skinrig::image::Image;
use skinrig::io::{self, ExrCompression, Transfer8};
use skinrig::pattern::PatternSet;
use skinrig::session::config::{SessionConfig, DEFAULT_CONFIG_TOML};

// ---------------------------------------------------------------------------------------------
// What a reader may spend.

/// The pixel budget set for this process: far above the seeds (at most 16 x 16), far below what
/// a mutated header can declare.
const PIXEL_BUDGET: u64 = 1 << 14;

/// Most bytes one allocation, or one reader thread's live allocations, may take. The PNG/TIFF
/// decoders get an allocation limit of max(16 bytes a budget pixel, 64 MiB) (src/io/raster.rs),
/// so this is that floor with room for the decoder's own bookkeeping.
const ALLOC_LIMIT: usize = 96 << 20;

/// An allocation this large is refused outright (the process aborts naming its size) instead
/// of letting a bad header take the machine's memory.
const ALLOC_REFUSE: usize = 2 << 30;

/// A reader that takes longer than this on an input of a few KB is hung.
const CASE_DEADLINE: Duration = Duration::from_secs(20);

/// Counts what every thread allocates, so a case can check what its reader thread spent.
struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note_alloc(size: usize) {
    // try_with: allocations during a thread's teardown must not touch a destroyed slot.
    let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    let _ = LIVE.try_with(|live| {
        let now = live.get() + size as isize;
        live.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
}

fn note_free(size: usize) {
    let _ = LIVE.try_with(|live| live.set(live.get() - size as isize));
}

/// Refuses a block over [`ALLOC_REFUSE`], else gets it from `get` and counts it.
fn counted(size: usize, get: impl FnOnce() -> *mut u8) -> *mut u8 {
    if size > ALLOC_REFUSE {
        return std::ptr::null_mut();
    }
    let p = get();
    if !p.is_null() {
        note_alloc(size);
    }
    p
}

// SAFETY: every call forwards to `System` with the same layout; the bookkeeping allocates
// nothing (const-initialised thread-locals of `Cell`).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted(layout.size(), || unsafe { System.alloc(layout) })
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        counted(layout.size(), || unsafe { System.alloc_zeroed(layout) })
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note_free(layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > ALLOC_REFUSE {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            note_free(layout.size());
            note_alloc(new_size);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// What one case's reader did.
struct Outcome {
    /// `Ok(())` or the error's message.
    result: Result<(), String>,
    elapsed: Duration,
    largest_alloc: usize,
    peak_live: isize,
}

/// Runs `read` on a thread of its own (2 MiB of stack, what a test or a tokio worker has) and
/// checks the outcome; `what` names the input in a failure.
fn run_case<E: std::fmt::Display>(
    what: &str,
    limit: usize,
    read: impl FnOnce() -> Result<(), E> + Send + 'static,
) -> Result<(), TestCaseError> {
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .stack_size(2 << 20)
        .spawn(move || {
            let start = Instant::now();
            let result = read().map_err(|e| e.to_string());
            let elapsed = start.elapsed();
            let outcome = Outcome {
                result,
                elapsed,
                largest_alloc: LARGEST.with(Cell::get),
                peak_live: PEAK.with(Cell::get),
            };
            let _ = tx.send(outcome);
        })
        .map_err(|e| TestCaseError::fail(format!("cannot spawn the reader thread: {e}")))?;
    let outcome = match rx.recv_timeout(CASE_DEADLINE) {
        Ok(o) => o,
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            // The thread is left running: the test fails anyway, and it cannot be stopped.
            return Err(TestCaseError::fail(format!(
                "{what}: the reader did not return within {CASE_DEADLINE:?}"
            )));
        }
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
            let panic = handle
                .join()
                .err()
                .map(|p| {
                    p.downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "<non-string panic>".into())
                })
                .unwrap_or_default();
            return Err(TestCaseError::fail(format!(
                "{what}: the reader panicked: {panic}"
            )));
        }
    };
    let _ = handle.join();
    prop_assert!(
        outcome.largest_alloc <= limit,
        "{}: one allocation of {} bytes (limit {})",
        what,
        outcome.largest_alloc,
        limit
    );
    prop_assert!(
        outcome.peak_live <= limit as isize,
        "{}: {} bytes live at once (limit {})",
        what,
        outcome.peak_live,
        limit
    );
    prop_assert!(
        outcome.elapsed < CASE_DEADLINE,
        "{}: took {:?}",
        what,
        outcome.elapsed
    );
    if let Err(message) = &outcome.result {
        let trimmed = message.trim_end();
        prop_assert!(!trimmed.is_empty(), "{}: an empty error message", what);
        prop_assert!(
            !trimmed.ends_with(':'),
            "{}: the message ends in an empty cause: {:?}",
            what,
            message
        );
    }
    Ok(())
}

fn set_budget() {
    io::set_max_image_pixels(PIXEL_BUDGET).expect("a positive budget");
}

fn cases(default: u32) -> u32 {
    std::env::var("SKINRIG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(default)
}

fn config(default_cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases: cases(default_cases),
        // Shrinking a byte string can take thousands of steps; a bounded search still gives a
        // small input.
        max_shrink_iters: 2048,
        ..ProptestConfig::default()
    }
}

// ---------------------------------------------------------------------------------------------
// Mutations.

/// One edit of a valid file.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(Index, u8),
    Set(Index, u8),
    Insert(Index, Vec<u8>),
    Delete(Index, usize),
    Truncate(Index),
    /// Overwrites bytes at a position with a hostile token (same length or longer).
    Overwrite(Index, Vec<u8>),
    /// Inserts a hostile token.
    Splice(Index, Vec<u8>),
    /// Repeats a slice many times: very long lines and fields.
    Repeat(Index, usize, usize),
}

fn apply(seed: &[u8], edits: &[Mutation]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for m in edits {
        let at = |i: &Index, len: usize| if len == 0 { 0 } else { i.index(len) };
        match m {
            Mutation::Flip(i, bit) => {
                if !b.is_empty() {
                    let k = at(i, b.len());
                    b[k] ^= 1 << (bit % 8);
                }
            }
            Mutation::Set(i, v) => {
                if !b.is_empty() {
                    let k = at(i, b.len());
                    b[k] = *v;
                }
            }
            Mutation::Insert(i, bytes) | Mutation::Splice(i, bytes) => {
                let k = at(i, b.len() + 1);
                b.splice(k..k, bytes.iter().copied());
            }
            Mutation::Delete(i, n) => {
                if !b.is_empty() {
                    let k = at(i, b.len());
                    let end = (k + n).min(b.len());
                    b.drain(k..end);
                }
            }
            Mutation::Truncate(i) => {
                let k = at(i, b.len() + 1);
                b.truncate(k);
            }
            Mutation::Overwrite(i, bytes) => {
                if !b.is_empty() {
                    let k = at(i, b.len());
                    let end = (k + bytes.len()).min(b.len());
                    b.splice(k..end, bytes.iter().copied());
                }
            }
            Mutation::Repeat(i, n, times) => {
                if !b.is_empty() {
                    let k = at(i, b.len());
                    let end = (k + n).min(b.len());
                    let piece = b[k..end].to_vec();
                    let copies: Vec<u8> = piece
                        .iter()
                        .copied()
                        .cycle()
                        .take(piece.len() * times)
                        .collect();
                    b.splice(end..end, copies);
                }
            }
        }
    }
    b
}

/// Header-field values that declare huge or impossible sizes, as 4-byte little- and big-endian
/// integers and floats.
fn binary_tokens() -> Vec<Vec<u8>> {
    let mut t: Vec<Vec<u8>> = Vec::new();
    for v in [
        0u32,
        1,
        0x7fff_ffff,
        0x8000_0000,
        0xffff_ffff,
        100_000,
        65_535,
        65_536,
        0x0001_0001,
    ] {
        t.push(v.to_le_bytes().to_vec());
        t.push(v.to_be_bytes().to_vec());
    }
    for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, -1.0] {
        t.push(v.to_le_bytes().to_vec());
    }
    t.push(u64::MAX.to_le_bytes().to_vec());
    t.push((1u64 << 40).to_le_bytes().to_vec());
    t.push(vec![0; 64]);
    t.push(vec![0xff; 64]);
    t
}

/// Text that parsers and validators must survive: numbers at and past f64's range, NaN and
/// infinities, BOMs and control characters, TOML structure.
fn text_tokens() -> Vec<Vec<u8>> {
    let mut t: Vec<Vec<u8>> = [
        "1e308",
        "-1e308",
        "9e300",
        "1e-300",
        "-1e-300",
        "1e999",
        "4.9e-324",
        "NaN",
        "nan",
        "inf",
        "-inf",
        "+inf",
        "-0",
        "0",
        "-1",
        "18446744073709551616",
        "9223372036854775807",
        "-9223372036854775809",
        "4294967296",
        "99999999999999999999999999999999999999",
        "0x7fffffff",
        "1_000_000",
        "1979-05-27T07:32:00Z",
        "\u{feff}",
        "\u{0}",
        "\r",
        "\r\n",
        "\n",
        "\t",
        ",",
        ",,,,",
        "#",
        "\"",
        "'''",
        "\"\"\"",
        "\\u0000",
        "=",
        "[",
        "]",
        "{",
        "}",
        "[[group]]\n",
        "[[group]]\nkind = \"checker\"\nsquare_px = 1\nshifts = [64, 64]\n",
        "[[group]]\nkind = \"stripes\"\nperiod_px = 1e300\n",
        "[[group]]\nkind = \"sinusoid\"\nperiod_px = 4.9e-324\nshifts = 100000\n",
        "[[group]]\nkind = \"line\"\n",
        "shifts = [100000, 100000]\n",
        "shifts = [5, 5, 5]\n",
        "square_px = 1e308\n",
        "width = 4294967295\n",
        "height = 100000\n",
        "line_index = 99\n",
        "region_px = [0, 0, 4294967295, 4294967295]\n",
        "exposure_us = 1e308\n",
        "exposures_us = [1e-300, 1e308, nan]\n",
        "pattern_set = \"/dev/zero\"\n",
        "pattern_set = \"\"\n",
        "[sim]\n",
        "[rig.camera]\n",
        "\u{e9}\u{2003}\u{1F600}",
        "x_mm,L,stderr\n",
        "r_mm,R_per_mm2\n",
        "0,1e308,1e-300\n",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    t.push(vec![0xff, 0xfe]);
    t.push(vec![0xc3]);
    t.push(b"9".repeat(5000));
    t.push(b"a".repeat(70_000));
    t.push(format!("x = {}1{}\n", "[".repeat(5000), "]".repeat(5000)).into_bytes());
    t.push(format!("x = {}\n", "{ a = ".repeat(3000)).into_bytes());
    t.push(format!("[{}]\n", vec!["a"; 3000].join(".")).into_bytes());
    t.push(b"0.5,1\n".repeat(2000));
    t
}

fn mutation(tokens: Vec<Vec<u8>>) -> impl Strategy<Value = Mutation> {
    let tok = prop::sample::select(tokens);
    prop_oneof![
        3 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Flip(i, b)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        1 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, v)| Mutation::Insert(i, v)),
        1 => (any::<Index>(), 1usize..64).prop_map(|(i, n)| Mutation::Delete(i, n)),
        1 => any::<Index>().prop_map(Mutation::Truncate),
        2 => (any::<Index>(), tok.clone()).prop_map(|(i, t)| Mutation::Overwrite(i, t)),
        2 => (any::<Index>(), tok).prop_map(|(i, t)| Mutation::Splice(i, t)),
        1 => (any::<Index>(), 1usize..32, 2usize..400)
            .prop_map(|(i, n, k)| Mutation::Repeat(i, n, k)),
    ]
}

/// A seed (one of `seeds`) and 1..=4 edits of it.
fn mutated(
    seeds: Vec<Vec<u8>>,
    tokens: Vec<Vec<u8>>,
) -> impl Strategy<Value = (usize, Vec<Mutation>)> {
    (
        0..seeds.len(),
        prop::collection::vec(mutation(tokens), 1..=4),
    )
}

fn arbitrary_bytes() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(any::<u8>(), 0..2048)
}

// ---------------------------------------------------------------------------------------------
// Seeds: valid files.

fn counts(w: usize, h: usize, c: usize) -> Image {
    let data = (0..w * h * c)
        .map(|i| ((i * 7919) % 65536) as f32)
        .collect();
    Image::from_vec(w, h, c, data).expect("a valid shape")
}

fn radiance(w: usize, h: usize, c: usize) -> Image {
    let data = (0..w * h * c).map(|i| (i as f32 * 0.37).sin()).collect();
    Image::from_vec(w, h, c, data).expect("a valid shape")
}

/// Bytes of files written by `write` into a scratch folder.
fn written(name: &str, write: impl FnOnce(&Path)) -> Vec<u8> {
    let dir = tempfile::tempdir().expect("a scratch folder");
    let p = dir.path().join(name);
    write(&p);
    std::fs::read(&p).expect("the file just written")
}

fn exr_seeds() -> Vec<Vec<u8>> {
    let mut seeds = Vec::new();
    for (c, compression) in [
        (3, ExrCompression::None),
        (1, ExrCompression::None),
        (3, ExrCompression::Zip),
        (3, ExrCompression::Piz),
        (4, ExrCompression::None),
    ] {
        seeds.push(written("s.exr", |p| {
            io::write_exr(p, &radiance(7, 5, c), compression).expect("EXR written")
        }));
    }
    seeds.push(written("layers.exr", |p| {
        let (a, b) = (radiance(6, 4, 3), radiance(6, 4, 1));
        io::write_exr_layers(p, &[("direct", &a), ("mask", &b)], ExrCompression::Zip)
            .expect("layered EXR written")
    }));
    seeds
}

/// Gray and RGB 16-bit counts, and `third` (an 8-bit PNG, a float TIFF), through `write16`.
fn raster_seeds(
    ext: &str,
    write16: fn(&Path, &Image, f32) -> Result<(), io::IoLayerError>,
    third: impl FnOnce(&Path),
) -> Vec<Vec<u8>> {
    let mut seeds: Vec<Vec<u8>> = [counts(7, 5, 1), counts(6, 4, 3)]
        .iter()
        .map(|im| {
            written(&format!("s.{ext}"), |p| {
                write16(p, im, 1.0).expect("file written")
            })
        })
        .collect();
    seeds.push(written(&format!("t.{ext}"), third));
    seeds
}

fn png_seeds() -> Vec<Vec<u8>> {
    raster_seeds("png", io::write_png16, |p| {
        io::write_png8_gray(p, 9, 3, &(0u8..27).collect::<Vec<_>>()).expect("PNG written")
    })
}

fn tiff_seeds() -> Vec<Vec<u8>> {
    raster_seeds("tiff", io::write_tiff16, |p| {
        io::write_tiff_f32(p, &radiance(5, 3, 3)).expect("TIFF written")
    })
}

fn csv_seeds() -> Vec<Vec<u8>> {
    let line: String = (0..12)
        .map(|i| {
            format!(
                "{},{},{}\n",
                -1.5 + 0.25 * f64::from(i),
                1.0 / (1.0 + f64::from(i)),
                0.01
            )
        })
        .collect();
    let point: String = (0..10)
        .map(|i| format!("{},{:e}\n", 0.1 * f64::from(i), (-f64::from(i)).exp()))
        .collect();
    vec![
        format!("# a measured line profile\nx_mm,L,stderr\n{line}").into_bytes(),
        format!("r_mm,R_per_mm2\n{point}").into_bytes(),
        format!("\u{feff}x_mm,L_per_mm\n{}", point.replace(",", " , ")).into_bytes(),
    ]
}

fn config_seeds() -> Vec<Vec<u8>> {
    let mut seeds = vec![DEFAULT_CONFIG_TOML.as_bytes().to_vec()];
    for extra in [
        include_str!("../config/sim-phantom.toml"),
        include_str!("../config/sim-two-layer.toml"),
    ] {
        seeds.push(extra.as_bytes().to_vec());
    }
    seeds
}

fn pattern_seeds() -> Vec<Vec<u8>> {
    PatternSet::shipped_names()
        .iter()
        .map(|n| {
            PatternSet::shipped_toml(n)
                .expect("a shipped set")
                .as_bytes()
                .to_vec()
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The readers, each on a file as the commands read them.

/// A reader as a command calls it on a file; the error as its message.
type Reader = fn(&Path) -> Result<(), String>;

/// Writes `bytes` to a scratch file named `name` and runs each reader on its path, each as one
/// checked case.
fn on_file(name: &str, bytes: &[u8], readers: &[(&str, Reader)]) -> Result<(), TestCaseError> {
    let dir = tempfile::tempdir().map_err(|e| TestCaseError::fail(e.to_string()))?;
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    for (reader, read) in readers {
        let what = format!("{reader} on {name} of {} bytes", bytes.len());
        let (p, read) = (path.clone(), *read);
        run_case(&what, ALLOC_LIMIT, move || read(&p))?;
    }
    Ok(())
}

fn text<T, E: std::fmt::Display>(r: Result<T, E>) -> Result<(), String> {
    r.map(|_| ()).map_err(|e| e.to_string())
}

const EXR_READERS: &[(&str, Reader)] = &[
    ("read_image_kind", |p| {
        text(io::read_image_kind(p, Transfer8::Linear))
    }),
    ("read_exr_layers", |p| text(io::read_exr_layers(p))),
];

const RASTER_READERS: &[(&str, Reader)] = &[
    ("read_image_kind linear", |p| {
        text(io::read_image_kind(p, Transfer8::Linear))
    }),
    ("read_image_kind sRGB", |p| {
        text(io::read_image_kind(p, Transfer8::Srgb))
    }),
];

/// As `skinrig fit --profile` reads it.
fn read_profile(p: &Path) -> Result<(), String> {
    let text =
        io::read_text_limited(p, "profile", io::MAX_TABLE_BYTES).map_err(|e| e.to_string())?;
    Profile::parse_csv(&text, &p.display().to_string())
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// As `skinrig config FILE` reads it: parse, validate, the checks before any device opens,
/// and the resolved config printed back.
fn read_config(p: &Path) -> Result<(), String> {
    let cfg = SessionConfig::from_file(p).map_err(|e| e.to_string())?;
    skinrig::session::plan::check_before_devices(&cfg).map_err(|e| e.to_string())?;
    text(toml::to_string_pretty(&cfg))
}

/// As `skinrig patterns show FILE` reads it: parse, validate, the coverage report, and the
/// set written back.
fn read_pattern_set(p: &Path) -> Result<(), String> {
    let set = PatternSet::from_file(p).map_err(|e| e.to_string())?;
    let _ = set.coverage();
    text(set.to_toml_string())
}

const PROFILE_READERS: &[(&str, Reader)] = &[("Profile::parse_csv", read_profile)];
const CONFIG_READERS: &[(&str, Reader)] = &[("SessionConfig + check_before_devices", read_config)];
const PATTERN_READERS: &[(&str, Reader)] = &[("PatternSet::from_file", read_pattern_set)];

// ---------------------------------------------------------------------------------------------
// The targets.

// Default case counts: decoding an image costs ~10x parsing a text file, and the whole file
// stays under a minute in a debug build on two busy cores.

proptest! {
    #![proptest_config(config(300))]

    #[test]
    fn exr_reader_survives_mutated_files((seed, edits) in mutated(exr_seeds(), binary_tokens())) {
        set_budget();
        let bytes = apply(&exr_seeds()[seed], &edits);
        on_file("f.exr", &bytes, EXR_READERS)?;
    }

    #[test]
    fn png_reader_survives_mutated_files((seed, edits) in mutated(png_seeds(), binary_tokens())) {
        set_budget();
        let bytes = apply(&png_seeds()[seed], &edits);
        on_file("f.png", &bytes, RASTER_READERS)?;
    }

    #[test]
    fn tiff_reader_survives_mutated_files((seed, edits) in mutated(tiff_seeds(), binary_tokens())) {
        set_budget();
        let bytes = apply(&tiff_seeds()[seed], &edits);
        on_file("f.tiff", &bytes, RASTER_READERS)?;
    }

}

proptest! {
    #![proptest_config(config(2000))]

    #[test]
    fn profile_reader_survives_mutated_files((seed, edits) in mutated(csv_seeds(), text_tokens())) {
        let bytes = apply(&csv_seeds()[seed], &edits);
        on_file("p.csv", &bytes, PROFILE_READERS)?;
    }

    #[test]
    fn config_reader_survives_mutated_files((seed, edits) in mutated(config_seeds(), text_tokens())) {
        let bytes = apply(&config_seeds()[seed], &edits);
        on_file("c.toml", &bytes, CONFIG_READERS)?;
    }

    #[test]
    fn pattern_set_reader_survives_mutated_files(
        (seed, edits) in mutated(pattern_seeds(), text_tokens())
    ) {
        let bytes = apply(&pattern_seeds()[seed], &edits);
        on_file("s.toml", &bytes, PATTERN_READERS)?;
    }

}

proptest! {
    #![proptest_config(config(600))]

    #[test]
    fn every_reader_survives_arbitrary_bytes(bytes in arbitrary_bytes()) {
        on_file("p.csv", &bytes, PROFILE_READERS)?;
        on_file("c.toml", &bytes, CONFIG_READERS)?;
        on_file("s.toml", &bytes, PATTERN_READERS)?;
    }

    /// Arbitrary bytes behind each format's signature, so the decoders get past their first
    /// check.
    #[test]
    fn image_readers_survive_arbitrary_bytes_behind_a_signature(
        (sig, rest) in (0usize..4, arbitrary_bytes())
    ) {
        set_budget();
        let (name, magic, readers): (&str, &[u8], _) = match sig {
            0 => ("f.exr", &[0x76, 0x2f, 0x31, 0x01, 2, 0, 0, 0], EXR_READERS),
            1 => ("f.png", b"\x89PNG\r\n\x1a\n", RASTER_READERS),
            2 => ("f.tif", b"II*\0", RASTER_READERS),
            _ => ("f.tif", b"MM\0*", RASTER_READERS),
        };
        let bytes = [magic, &rest].concat();
        on_file(name, &bytes, readers)?;
    }
}

/// A little-endian classic TIFF of 4 × 4 gray 8-bit samples whose first IFD has `extra`
/// entries (tag, type, count, value or offset) in place of, or after, its own.
fn tiff_with(extra: &[(u16, u16, u32, u32)]) -> Vec<u8> {
    let mut entries = vec![
        (256u16, 3u16, 1u32, 4u32), // ImageWidth
        (257, 3, 1, 4),             // ImageLength
        (258, 3, 1, 8),             // BitsPerSample
        (262, 3, 1, 1),             // PhotometricInterpretation: black is zero
    ];
    entries.retain(|e| extra.iter().all(|x| x.0 != e.0));
    entries.extend_from_slice(extra);
    entries.sort_by_key(|e| e.0);
    let mut b = b"II*\0".to_vec();
    b.extend(8u32.to_le_bytes());
    b.extend((entries.len() as u16).to_le_bytes());
    for (tag, ty, count, value) in entries {
        b.extend(tag.to_le_bytes());
        b.extend(ty.to_le_bytes());
        b.extend(count.to_le_bytes());
        b.extend(value.to_le_bytes());
    }
    b.extend(0u32.to_le_bytes());
    b
}

/// Regression: the `tiff` crate parses the first IFD under its own 256 MiB limits before ours
/// reach it, reserving a `Value` (tens of bytes) for each value a tag declares, so a file of a
/// hundred bytes whose tag declared a few million values made it reserve up to 256 MB (197 MB in
/// the shrunk fuzz case), and the allowance for TIFF was 272 MiB. The IFD is now checked first
/// and TIFF gets what every other format gets.
#[test]
fn tiff_tag_declaring_millions_of_values_reserves_nothing() {
    set_budget();
    for (tag, ty, count) in [
        (273u16, 4u16, 8_000_000u32), // StripOffsets, LONG
        (279, 4, 6_000_000),          // StripByteCounts, LONG
        (273, 3, 7_000_000),          // StripOffsets, SHORT
        (258, 3, 5_000_000),          // BitsPerSample, SHORT
        (339, 3, 4_000_000),          // SampleFormat (the `image` crate reads it too)
    ] {
        let bytes = tiff_with(&[(tag, ty, count, 8), (278, 3, 1, 4)]);
        on_file("f.tiff", &bytes, RASTER_READERS).expect("bounded");
        let dir = tempfile::tempdir().expect("a temp dir");
        let path = dir.path().join("g.tiff");
        std::fs::write(&path, &bytes).expect("written");
        let e = io::read_image_kind(&path, Transfer8::Linear).expect_err("refused");
        let want = format!("tag {tag} declares {count} values");
        assert!(e.to_string().contains(&want), "{e}");
    }
    // A header declaring a huge image is refused from the IFD as well.
    let huge = tiff_with(&[(256, 4, 1, 1 << 30), (257, 4, 1, 1 << 30)]);
    on_file("f.tiff", &huge, RASTER_READERS).expect("bounded");
}
