//! Tests of the pattern layer as a whole: rasters, sets, coverage, parsing errors.

use proptest::prelude::*;

use super::*;

fn frame(kind: PatternKind) -> Pattern {
    Pattern {
        name: "t".to_string(),
        kind,
        group: 0,
    }
}

fn rows(raster: &[u8], width: usize) -> Vec<String> {
    raster
        .chunks(width)
        .map(|r| {
            r.iter()
                .map(|&d| if d == 255 { '#' } else { '.' })
                .collect()
        })
        .collect()
}

// ---------------------------------------------------------------- exact rasters

#[test]
fn checker_raster_hand_checked() {
    let g = GammaTable::default();
    let p = frame(PatternKind::Checker {
        square_px: 2,
        offset_px: [0, 0],
    });
    assert_eq!(
        rows(&p.render_u8(6, 4, &g), 6),
        ["##..##", "##..##", "..##..", "..##.."]
    );
    // Shifted right by 1 and down by 3: the lit square that started at (0, 0) now starts at
    // (1, 3), and its row of squares spans y = 3..5; rows 1..3 hold the squares above it
    // (opposite parity), row 0 the ones above those.
    let p = frame(PatternKind::Checker {
        square_px: 2,
        offset_px: [1, 3],
    });
    assert_eq!(
        rows(&p.render_u8(6, 4, &g), 6),
        [".##..#", "#..##.", "#..##.", ".##..#"]
    );
}

#[test]
fn stripes_raster_hand_checked() {
    let g = GammaTable::default();
    let v = frame(PatternKind::Stripes {
        orientation: Orientation::Vertical,
        width_px: 1,
        period_px: 3,
        offset_px: 2,
    });
    assert_eq!(rows(&v.render_u8(7, 2, &g), 7), ["..#..#.", "..#..#."]);
    let h = frame(PatternKind::Stripes {
        orientation: Orientation::Horizontal,
        width_px: 2,
        period_px: 4,
        offset_px: 1,
    });
    assert_eq!(
        rows(&h.render_u8(3, 6, &g), 3),
        ["...", "###", "###", "...", "...", "###"]
    );
}

#[test]
fn line_raster_follows_the_half_open_centre_rule() {
    let g = GammaTable::default();
    let line = |position_px, width_px| {
        frame(PatternKind::Line {
            orientation: Orientation::Vertical,
            position_px,
            width_px,
        })
    };
    // Centre 3, width 2: centres in [2, 4) are 2.5 and 3.5 → x = 2, 3.
    assert_eq!(rows(&line(3.0, 2.0).render_u8(6, 1, &g), 6), ["..##.."]);
    // Centre 3.5 (middle of pixel 3), width 2: [2.5, 4.5) holds 2.5, 3.5 → x = 2, 3.
    assert_eq!(rows(&line(3.5, 2.0).render_u8(6, 1, &g), 6), ["..##.."]);
    // Centre 3.5, width 3: [2, 5) holds 2.5, 3.5, 4.5 → x = 2, 3, 4.
    assert_eq!(rows(&line(3.5, 3.0).render_u8(6, 1, &g), 6), ["..###."]);
    // Width 1.5 at 3.2: [2.45, 3.95) holds 2.5, 3.5 → x = 2, 3.
    assert_eq!(rows(&line(3.2, 1.5).render_u8(6, 1, &g), 6), ["..##.."]);
    let h = frame(PatternKind::Line {
        orientation: Orientation::Horizontal,
        position_px: 1.5,
        width_px: 1.0,
    });
    // [1, 2) holds the centre 1.5 of row 1 only.
    assert_eq!(rows(&h.render_u8(2, 3, &g), 2), ["..", "##", ".."]);
}

#[test]
fn flat_frames() {
    let g = GammaTable::default();
    assert!(frame(PatternKind::White)
        .render_u8(3, 2, &g)
        .iter()
        .all(|&d| d == 255));
    assert!(frame(PatternKind::Black)
        .render_u8(3, 2, &g)
        .iter()
        .all(|&d| d == 0));
    assert_eq!(frame(PatternKind::White).render_linear(2, 2, &g), [1.0; 4]);
    assert_eq!(frame(PatternKind::Black).lit_fraction(), 0.0);
    assert_eq!(frame(PatternKind::White).lit_fraction(), 1.0);
    assert_eq!(frame(PatternKind::White).period_px(), None);
    assert!(frame(PatternKind::White).render_u8(0, 5, &g).is_empty());
}

#[test]
fn sinusoid_values_hand_checked() {
    let g = GammaTable::linear();
    // Period 4, phase 0: centres u = 0.5, 1.5, 2.5, 3.5 → angles π/4, 3π/4, 5π/4, 7π/4,
    // intensity 0.5 ± 0.5·√½ = 0.853553 / 0.146447 → drive round(217.66) = 218, round(37.34) = 37.
    let p = frame(PatternKind::Sinusoid {
        orientation: Orientation::Vertical,
        period_px: 4.0,
        phase_index: 0,
        phases: 4,
    });
    assert_eq!(p.render_u8(4, 1, &g), [218, 37, 37, 218]);
    assert_eq!(p.linear_value(0, 7, &g), 218.0 / 255.0);
    // Phase k = 1 of 4 shifts by a quarter period: cos(θ − π/2) = sin θ.
    let p1 = frame(PatternKind::Sinusoid {
        orientation: Orientation::Vertical,
        period_px: 4.0,
        phase_index: 1,
        phases: 4,
    });
    assert_eq!(p1.render_u8(4, 1, &g), [218, 218, 37, 37]);
    // Through a 2.2 power law, linear 0.853553 needs drive 255·0.853553^(1/2.2) = 237.3 → 237.
    let g22 = GammaTable::power(2.2).unwrap();
    assert_eq!(p.drive_value(0, 0, &g22), 237);
    assert_eq!(
        p.linear_value(0, 0, &g22),
        ((237.0f64 / 255.0).powf(2.2)) as f32
    );
    match p1.role() {
        PatternRole::Sinusoid {
            phase_index,
            phases,
            phase_rad,
        } => {
            assert_eq!((phase_index, phases), (1, 4));
            assert!((phase_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        }
        other => panic!("wrong role {other:?}"),
    }
}

#[test]
fn per_pixel_values_equal_the_render() {
    let g = GammaTable::power(2.2).unwrap();
    let kinds = [
        PatternKind::Checker {
            square_px: 3,
            offset_px: [2, 5],
        },
        PatternKind::Stripes {
            orientation: Orientation::Horizontal,
            width_px: 3,
            period_px: 7,
            offset_px: 4,
        },
        PatternKind::Sinusoid {
            orientation: Orientation::Horizontal,
            period_px: 5.5,
            phase_index: 2,
            phases: 3,
        },
        PatternKind::Line {
            orientation: Orientation::Vertical,
            position_px: 4.25,
            width_px: 2.5,
        },
        PatternKind::White,
    ];
    let (w, h) = (13u32, 11u32);
    for kind in kinds {
        let p = frame(kind);
        let raster = p.render_u8(w, h, &g);
        let lin = p.render_linear(w, h, &g);
        assert_eq!(raster.len(), (w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                assert_eq!(
                    raster[i],
                    p.drive_value(x, y, &g),
                    "{:?} at {x},{y}",
                    p.kind
                );
                assert_eq!(lin[i], p.linear_value(x, y, &g));
            }
        }
    }
}

// ---------------------------------------------------------------- lit fractions

#[test]
fn lit_fraction_exact_over_whole_periods() {
    let g = GammaTable::default();
    let checker = frame(PatternKind::Checker {
        square_px: 3,
        offset_px: [1, 4],
    });
    assert_eq!(checker.lit_fraction(), 0.5);
    assert_eq!(checker.raster_lit_fraction(12, 18, &g), 0.5);
    assert_eq!(checker.period_px(), Some([6.0, 6.0]));
    let stripes = frame(PatternKind::Stripes {
        orientation: Orientation::Vertical,
        width_px: 3,
        period_px: 8,
        offset_px: 5,
    });
    assert_eq!(stripes.lit_fraction(), 0.375);
    assert_eq!(stripes.raster_lit_fraction(16, 3, &g), 0.375);
    assert_eq!(stripes.period_px(), Some([8.0, f64::INFINITY]));
    // A raster that cuts the period: 10 columns with offset 5 hold lit columns 5, 6, 7 → 0.3.
    assert_eq!(stripes.raster_lit_fraction(10, 3, &g), 0.3);
    // A cut checker: 3×1 raster of 2 px squares → "##." → 2/3.
    let c2 = frame(PatternKind::Checker {
        square_px: 2,
        offset_px: [0, 0],
    });
    assert_eq!(c2.raster_lit_fraction(3, 1, &g), 2.0 / 3.0);
    assert_eq!(c2.raster_lit_fraction(0, 4, &g), 0.0);
}

#[test]
fn raster_fraction_counts_pixels() {
    let g = GammaTable::default();
    let kinds = [
        PatternKind::Checker {
            square_px: 4,
            offset_px: [3, 1],
        },
        PatternKind::Stripes {
            orientation: Orientation::Horizontal,
            width_px: 2,
            period_px: 5,
            offset_px: 1,
        },
        PatternKind::Line {
            orientation: Orientation::Vertical,
            position_px: 6.0,
            width_px: 3.0,
        },
    ];
    for kind in kinds {
        let p = frame(kind);
        let (w, h) = (17u32, 9u32);
        let lit = p.render_u8(w, h, &g).iter().filter(|&&d| d == 255).count();
        assert_eq!(
            p.raster_lit_fraction(w, h, &g),
            lit as f64 / f64::from(w * h),
            "{:?}",
            p.kind
        );
    }
}

// ---------------------------------------------------------------- sinusoids

#[test]
fn sinusoid_phases_sum_to_a_constant() {
    // Σ_k cos(θ − 2πk/N) = 0, so Σ_k linear = N/2 at every pixel, up to the 8-bit
    // quantisation (≤ 0.5/255 per frame with gamma 1).
    for n in [3usize, 4, 5, 8] {
        let set = PatternSet::from_toml_str(
            &format!(
                "name = \"s\"\ngamma = 1.0\n[[group]]\nkind = \"sinusoid\"\norientation = \
                 \"vertical\"\nperiod_px = 7.3\nphases = {n}\n"
            ),
            "inline",
        )
        .unwrap();
        let (w, h) = (40u32, 2u32);
        let frames: Vec<Vec<f32>> = set
            .patterns
            .iter()
            .map(|p| p.render_linear(w, h, &set.gamma))
            .collect();
        assert_eq!(frames.len(), n);
        let mut worst = 0.0f64;
        for i in 0..(w * h) as usize {
            let s: f64 = frames.iter().map(|f| f64::from(f[i])).sum();
            worst = worst.max((s - n as f64 / 2.0).abs());
        }
        assert!(worst <= n as f64 * 0.5 / 255.0 + 1e-6, "N = {n}: {worst}");
        // The quantised values do differ from the ideal ones (else the test above is idle).
        assert!(worst > 0.0);
    }
}

#[test]
fn sinusoid_phase_recovered_by_n_step_estimator() {
    // φ = atan2(Σ I_k sin δ_k, Σ I_k cos δ_k) with δ_k = 2πk/N recovers 2π·u/period.
    let set = PatternSet::shipped("sinusoid-8").unwrap();
    let sin: Vec<&Pattern> = set
        .patterns
        .iter()
        .filter(|p| matches!(p.role(), PatternRole::Sinusoid { .. }))
        .collect();
    assert_eq!(sin.len(), 8);
    for x in 0..16u32 {
        let (mut s, mut c) = (0.0f64, 0.0f64);
        for p in &sin {
            let PatternRole::Sinusoid { phase_rad, .. } = p.role() else {
                unreachable!()
            };
            let v = f64::from(p.linear_value(x, 0, &set.gamma));
            s += v * phase_rad.sin();
            c += v * phase_rad.cos();
        }
        let want = std::f64::consts::TAU * (f64::from(x) + 0.5) / 16.0;
        let got = s.atan2(c).rem_euclid(std::f64::consts::TAU);
        let err = (got - want + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        assert!(err.abs() < 0.02, "x = {x}: {got} vs {want}");
    }
}

// ---------------------------------------------------------------- shipped sets

#[test]
fn every_shipped_set_parses_and_covers_its_period() {
    for &name in PatternSet::shipped_names() {
        let set = PatternSet::shipped(name).unwrap();
        assert_eq!(set.name, name);
        assert!(!set.description.is_empty());
        let n = set.patterns.len();
        assert_eq!(set.white_index(), Some(n - 2), "{name}");
        assert_eq!(set.black_index(), Some(n - 1), "{name}");
        for r in set.coverage() {
            assert!(r.covers_period, "{name}: {r}");
            if let Some(every) = r.every_pixel_lit_and_dark {
                assert!(every, "{name}: {r}");
            }
        }
        set.check_coverage(0.0).unwrap();
        set.check_coverage(1.0).unwrap();
        // Names are unique and usable as file names.
        for (i, p) in set.patterns.iter().enumerate() {
            assert!(p
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.'));
            assert_eq!(set.find(&p.name).map(|f| f.0), Some(i));
        }
        // Serialised back to TOML, it reads as the same set.
        let again = PatternSet::from_toml_str(&set.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again.patterns, set.patterns, "{name}");
        assert_eq!(again.gamma, set.gamma);
    }
    assert_eq!(PatternSet::shipped_names()[0], DEFAULT_SET);
}

#[test]
fn default_set_is_nayar_checker() {
    let set = PatternSet::shipped(DEFAULT_SET).unwrap();
    assert_eq!(set.spec(), &PatternSetSpec::default());
    assert_eq!(set.patterns.len(), 27);
    assert_eq!(set.patterns[0].name, "checker-s8-x0-y0");
    assert_eq!(set.patterns[1].name, "checker-s8-x3-y0");
    assert_eq!(set.patterns[5].name, "checker-s8-x0-y3");
    assert_eq!(set.patterns[24].name, "checker-s8-x13-y13");
    assert_eq!(set.patterns[25].name, "white");
    assert_eq!(set.patterns[26].name, "black");
    let cov = set.coverage();
    assert_eq!(cov.len(), 1);
    let r = &cov[0];
    assert_eq!(r.frames, (0..25).collect::<Vec<_>>());
    assert!(r.rounded_offsets);
    for a in &r.axes {
        assert_eq!(a.offsets_px, [0, 3, 6, 10, 13]);
        assert_eq!(a.max_step_px, 4);
        assert_eq!(a.ideal_step_px, 3.2);
    }
    // 8 − 2w ≥ 4 ⇔ w ≤ 2.
    set.check_coverage(2.0).unwrap();
    // Stripes 8 px lit in 16, step 2: 8 − 2w ≥ 2 ⇔ w ≤ 3.
    let stripes = PatternSet::shipped("stripes-vertical").unwrap();
    stripes.check_coverage(3.0).unwrap();
    assert!(stripes.check_coverage(3.01).is_err());
    let e = set.check_coverage(2.1).unwrap_err();
    match &e {
        PatternError::Coverage {
            group,
            step_px,
            limit_px,
            ..
        } => {
            assert_eq!(*group, 0);
            assert_eq!(*step_px, 4.0);
            assert!((limit_px - 3.8).abs() < 1e-12);
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("group 0 (checker)"), "{e}");
    let all: Vec<u8> = set.patterns[..25]
        .iter()
        .flat_map(|p| p.render_u8(16, 16, &set.gamma))
        .collect();
    assert!(all.iter().all(|&d| d == 0 || d == 255));
}

#[test]
fn roles_of_a_shipped_set() {
    let set = PatternSet::shipped("profile-line").unwrap();
    let roles: Vec<PatternRole> = set.patterns.iter().map(Pattern::role).collect();
    assert_eq!(
        roles,
        [
            PatternRole::Line,
            PatternRole::Line,
            PatternRole::Line,
            PatternRole::White,
            PatternRole::Black
        ]
    );
    assert_eq!(set.patterns[0].name, "line-v-w2-x128");
    assert!(set.coverage().is_empty());
    let p = &set.patterns[0];
    let raster = p.render_u8(200, 1, &set.gamma);
    let lit: Vec<usize> = (0..200).filter(|&i| raster[i] == 255).collect();
    assert_eq!(lit, [127, 128]);
    let st = PatternSet::shipped("stripes-horizontal").unwrap();
    assert_eq!(st.patterns[0].role(), PatternRole::HighFrequency);
    assert_eq!(st.patterns[1].name, "stripes-h-w8-p16-y2");
    assert_eq!(st.patterns[0].period_px(), Some([f64::INFINITY, 16.0]));
}

#[test]
fn resolve_names_and_paths() {
    assert_eq!(PatternSet::resolve("flat").unwrap().patterns.len(), 2);
    let e = PatternSet::resolve("nayar").unwrap_err().to_string();
    assert!(
        e.contains("`nayar`") && e.contains("nayar-checker, stripes-vertical"),
        "{e}"
    );
    let e = PatternSet::shipped("nope").unwrap_err();
    assert!(matches!(e, PatternError::UnknownShipped { .. }));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mine.toml");
    std::fs::write(
        &path,
        "name = \"mine\"\n[[group]]\nkind = \"stripes\"\norientation = \"vertical\"\n\
         width_px = 2\nperiod_px = 6\nshifts = 3\n",
    )
    .unwrap();
    let set = PatternSet::resolve(path.to_str().unwrap()).unwrap();
    assert_eq!(set.name, "mine");
    assert_eq!(set.origin(), path.display().to_string());
    let missing = dir.path().join("missing.toml");
    let e = PatternSet::resolve(missing.to_str().unwrap()).unwrap_err();
    assert!(matches!(e, PatternError::Io { .. }), "{e}");
    assert!(e.to_string().contains("missing.toml"));
}

// ---------------------------------------------------------------- coverage failures

#[test]
fn shifts_not_spanning_the_period_are_reported() {
    // Explicit 1 px steps, 4 shifts, over a 16 px period: offsets 0..3, wrap gap 13 px.
    let set = PatternSet::from_toml_str(
        "name = \"short\"\n\
         [[group]]\nkind = \"stripes\"\norientation = \"vertical\"\nwidth_px = 8\nperiod_px = 16\nshifts = 8\n\
         [[group]]\nkind = \"checker\"\nsquare_px = 8\nshifts = [4, 4]\nstep_px = [1, 4]\n\
         [[group]]\nkind = \"white\"\n",
        "short.toml",
    )
    .unwrap();
    let cov = set.coverage();
    assert_eq!(cov.len(), 2);
    assert!(cov[0].covers_period);
    let r = &cov[1];
    assert_eq!(r.group, 1);
    assert_eq!(r.frames, (8..24).collect::<Vec<_>>());
    assert!(!r.covers_period);
    assert!(!r.axes[0].covers_period && r.axes[1].covers_period);
    assert_eq!(r.axes[0].wrap_gap_px, 13);
    assert_eq!(r.axes[0].max_step_px, 13);
    // y covers, so every pixel still sees both states (no blur), but Nayar's criterion fails.
    assert_eq!(r.every_pixel_lit_and_dark, Some(true));
    let e = set.check_coverage(0.0).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("group 1 (checker)"), "{msg}");
    assert!(msg.contains("span only 3 of the 16 px period"), "{msg}");
    assert!(msg.contains("13 px"), "{msg}");
    assert!(matches!(e, PatternError::Coverage { group: 1, .. }));
}

#[test]
fn too_large_a_step_is_reported_with_step_and_limit() {
    let set = PatternSet::from_toml_str(
        "name = \"coarse\"\n[[group]]\nkind = \"stripes\"\norientation = \"horizontal\"\n\
         width_px = 4\nperiod_px = 20\nshifts = 4\n",
        "coarse.toml",
    )
    .unwrap();
    let r = &set.coverage()[0];
    assert_eq!(r.axes[0].axis, Axis::Y);
    assert_eq!(r.axes[0].offsets_px, [0, 5, 10, 15]);
    assert!(!r.covers_period);
    assert_eq!(r.every_pixel_lit_and_dark, Some(false));
    let msg = set.check_coverage(0.5).unwrap_err().to_string();
    assert!(msg.contains("shift step 5 px along Y"), "{msg}");
    assert!(msg.contains("limit s − 2w = 3 px"), "{msg}");
    assert!(msg.contains("group 0 (stripes)"), "{msg}");
    // A blur that leaves nothing fully lit.
    let msg = PatternSet::shipped("stripes-vertical")
        .unwrap()
        .check_coverage(4.0)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("leaves no fully lit"), "{msg}");
    assert!(PatternSet::shipped("flat")
        .unwrap()
        .check_coverage(f64::NAN)
        .is_err());
}

#[test]
fn sinusoid_coverage_nyquist_and_blur() {
    let s = |period: f64| {
        PatternSet::from_toml_str(
            &format!(
                "name = \"s\"\n[[group]]\nkind = \"sinusoid\"\norientation = \"horizontal\"\n\
                 period_px = {period:?}\nphases = 3\n"
            ),
            "s.toml",
        )
        .unwrap()
    };
    let ok = s(16.0);
    assert_eq!(ok.coverage()[0].nyquist_ok, Some(true));
    assert_eq!(ok.coverage()[0].period_px, [f64::INFINITY, 16.0]);
    ok.check_coverage(3.9).unwrap();
    let msg = ok.check_coverage(4.0).unwrap_err().to_string();
    assert!(msg.contains("must exceed 4w = 16 px"), "{msg}");
    let fine = s(2.0);
    assert_eq!(fine.coverage()[0].nyquist_ok, Some(false));
    assert!(!fine.coverage()[0].covers_period);
    let msg = fine.check_coverage(0.0).unwrap_err().to_string();
    assert!(msg.contains("Nyquist"), "{msg}");
}

// ---------------------------------------------------------------- parse errors

fn parse_err(text: &str) -> String {
    PatternSet::from_toml_str(text, "bad.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_toml_gives_clear_errors() {
    // Syntax error: file name and line.
    let e = parse_err("name = \"x\"\n[[group]\nkind = \"white\"\n");
    assert!(e.starts_with("bad.toml:2:"), "{e}");
    // Unknown kind: group, line and the known kinds.
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"white\"\n[[group]]\nkind = \"zebra\"\n");
    assert!(e.starts_with("bad.toml:5: group 1"), "{e}");
    assert!(e.contains("`zebra`"), "{e}");
    assert!(
        e.contains("checker, stripes, sinusoid, white, black, line"),
        "{e}"
    );
    // Unknown field inside a group.
    let e = parse_err(
        "name = \"x\"\n[[group]]\nkind = \"checker\"\nsquare_px = 8\nshifts = [2, 2]\nshift = 3\n",
    );
    assert!(e.contains("bad.toml:") && e.contains("shift"), "{e}");
    // Unknown top-level field.
    let e = parse_err("name = \"x\"\ncolour = 1\n[[group]]\nkind = \"white\"\n");
    assert!(e.starts_with("bad.toml:2:") && e.contains("colour"), "{e}");
    // Unknown field on a flat frame.
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"white\"\nlevel = 3\n");
    assert!(e.contains("level"), "{e}");
    // Missing field.
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"stripes\"\norientation = \"vertical\"\n");
    assert!(e.contains("width_px"), "{e}");
    // Wrong type and negative numbers.
    let e =
        parse_err("name = \"x\"\n[[group]]\nkind = \"checker\"\nsquare_px = -8\nshifts = [2, 2]\n");
    assert!(e.starts_with("bad.toml:4:13: group 0 (checker): "), "{e}");
    assert!(
        e.contains("`-8`") && e.contains("(at `square_px = -8`)"),
        "{e}"
    );
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"sinusoid\"\norientation = \"diagonal\"\nperiod_px = 8\nphases = 3\n");
    assert!(e.contains("diagonal") && e.contains("vertical"), "{e}");
    // Missing kind.
    let e = parse_err("name = \"x\"\n[[group]]\nsquare_px = 8\n");
    assert!(e.contains("kind"), "{e}");
}

#[test]
fn bad_values_give_clear_errors() {
    let group = |body: &str| parse_err(&format!("name = \"x\"\n[[group]]\n{body}\n"));
    let e = group("kind = \"checker\"\nsquare_px = 0\nshifts = [2, 2]");
    assert!(
        e.contains("group 0 (checker)") && e.contains("square_px"),
        "{e}"
    );
    let e = group("kind = \"checker\"\nsquare_px = 4\nshifts = [0, 2]");
    assert!(e.contains("shifts") && e.contains("along x"), "{e}");
    let e = group("kind = \"checker\"\nsquare_px = 4\nshifts = [2, 2]\nstep_px = [0, 1]");
    assert!(e.contains("step_px"), "{e}");
    let e = group("kind = \"checker\"\nsquare_px = 2\nshifts = [5, 2]");
    assert!(e.contains("same offset"), "{e}");
    let e = group(
        "kind = \"stripes\"\norientation = \"vertical\"\nwidth_px = 16\nperiod_px = 16\nshifts = 4",
    );
    assert!(
        e.contains("`width_px` = 16") && e.contains("less than period_px = 16"),
        "{e}"
    );
    let e = group(
        "kind = \"stripes\"\norientation = \"vertical\"\nwidth_px = 20\nperiod_px = 16\nshifts = 4",
    );
    assert!(e.contains("`width_px` = 20"), "{e}");
    let e = group("kind = \"stripes\"\norientation = \"vertical\"\nwidth_px = 4\nperiod_px = 8\nshifts = 3\nstep_px = 4");
    assert!(e.contains("same offset 0 px"), "{e}");
    let e = group("kind = \"sinusoid\"\norientation = \"vertical\"\nperiod_px = 16\nphases = 2");
    assert!(e.contains("`phases` = 2") && e.contains("N ≥ 3"), "{e}");
    let e = group("kind = \"sinusoid\"\norientation = \"vertical\"\nperiod_px = -1\nphases = 3");
    assert!(e.contains("period_px"), "{e}");
    let e = group("kind = \"line\"\norientation = \"vertical\"\nwidth_px = 2");
    assert!(e.contains("positions_px"), "{e}");
    let e = group("kind = \"line\"\norientation = \"vertical\"\nwidth_px = 2\nposition_px = 3\npositions_px = [4]");
    assert!(e.contains("not both"), "{e}");
    let e = group("kind = \"line\"\norientation = \"vertical\"\nwidth_px = 0\nposition_px = 3");
    assert!(e.contains("width_px"), "{e}");
    let e =
        group("kind = \"line\"\norientation = \"vertical\"\nwidth_px = 1\npositions_px = [3, -2]");
    assert!(e.contains("entry 1"), "{e}");
    // Order and duplicates.
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"white\"\n[[group]]\nkind = \"checker\"\nsquare_px = 2\nshifts = [2, 2]\n");
    assert!(
        e.contains("group 1 (checker)") && e.contains("order"),
        "{e}"
    );
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"black\"\n[[group]]\nkind = \"white\"\n");
    assert!(e.contains("order"), "{e}");
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"white\"\n[[group]]\nkind = \"white\"\n");
    assert!(e.contains("group 1 (white)"), "{e}");
    let e = parse_err("name = \"x\"\n[[group]]\nkind = \"line\"\norientation = \"vertical\"\nwidth_px = 1\npositions_px = [3, 3]\n");
    assert!(e.contains("line-v-w1-x3") && e.contains("already"), "{e}");
    // Set-level values.
    let e = parse_err("name = \"\"\n[[group]]\nkind = \"white\"\n");
    assert!(e.contains("name"), "{e}");
    let e = parse_err("name = \"x\"\n");
    assert!(e.contains("no [[group]]"), "{e}");
    let e = parse_err("name = \"x\"\ngamma = 0\n[[group]]\nkind = \"white\"\n");
    assert!(e.starts_with("bad.toml: gamma") && e.contains("> 0"), "{e}");
    let e = parse_err(
        "name = \"x\"\ngamma = 2.2\ngamma_levels = [1, 2]\n[[group]]\nkind = \"white\"\n",
    );
    assert!(e.contains("not both"), "{e}");
    let e = parse_err("name = \"x\"\ngamma_levels = [1, 2]\n[[group]]\nkind = \"white\"\n");
    assert!(
        e.starts_with("bad.toml:") && e.contains("256 entries"),
        "{e}"
    );
}

#[test]
fn measured_gamma_levels_are_used() {
    let levels: Vec<String> = (0..256).map(|d| format!("{}", (d * d) as f64)).collect();
    let set = PatternSet::from_toml_str(
        &format!(
            "name = \"m\"\ngamma_levels = [{}]\n[[group]]\nkind = \"sinusoid\"\n\
             orientation = \"vertical\"\nperiod_px = 10\nphases = 3\n",
            levels.join(", ")
        ),
        "m.toml",
    )
    .unwrap();
    assert_eq!(set.gamma.power_exponent(), None);
    // A square law: linear ½ is drive 255·√½ = 180.3 → 180 (nearest in light).
    assert_eq!(set.gamma.drive_for_linear(0.5), 180);
    assert_eq!(set.gamma.linear_for_drive(255), 1.0);
}

// ---------------------------------------------------------------- properties

/// Independent, brute-force evaluation of the checker rule for the property tests.
fn brute_checker(x: u32, y: u32, s: u32, o: [u32; 2]) -> bool {
    let ix = (i64::from(x) - i64::from(o[0])).div_euclid(i64::from(s));
    let iy = (i64::from(y) - i64::from(o[1])).div_euclid(i64::from(s));
    (ix + iy) % 2 == 0
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn checker_sets_are_binary_and_cover_every_pixel(
        square in 1u32..12,
        nx in 2u32..6,
        ny in 2u32..6,
        width in 1u32..40,
        height in 1u32..40,
    ) {
        // Skip shift counts the period cannot hold (they are rejected, tested elsewhere).
        prop_assume!(nx <= 2 * square && ny <= 2 * square);
        let text = format!(
            "name = \"p\"\n[[group]]\nkind = \"checker\"\nsquare_px = {square}\nshifts = [{nx}, {ny}]\n"
        );
        let set = PatternSet::from_toml_str(&text, "p").unwrap();
        prop_assert_eq!(set.patterns.len(), (nx * ny) as usize);
        let r = &set.coverage()[0];
        prop_assert!(r.covers_period);
        prop_assert_eq!(r.every_pixel_lit_and_dark, Some(true));
        let n = (width * height) as usize;
        let mut lit = vec![false; n];
        let mut dark = vec![false; n];
        for p in &set.patterns {
            let PatternKind::Checker { offset_px, .. } = p.kind else { unreachable!() };
            let raster = p.render_u8(width, height, &set.gamma);
            for (i, &d) in raster.iter().enumerate() {
                prop_assert!(d == 0 || d == 255);
                let (x, y) = (i as u32 % width, i as u32 / width);
                prop_assert_eq!(d == 255, brute_checker(x, y, square, offset_px));
                lit[i] |= d == 255;
                dark[i] |= d == 0;
            }
        }
        prop_assert!(lit.iter().all(|&l| l) && dark.iter().all(|&d| d));
    }

    #[test]
    fn coverage_flag_matches_rasters(
        square in 1u32..10,
        nx in 1u32..4,
        ny in 1u32..4,
        sx in 1u32..12,
        sy in 1u32..12,
    ) {
        // Explicit steps may or may not cover; the exact flag must agree with brute force over
        // one whole period.
        let text = format!(
            "name = \"p\"\n[[group]]\nkind = \"checker\"\nsquare_px = {square}\n\
             shifts = [{nx}, {ny}]\nstep_px = [{sx}, {sy}]\n"
        );
        let Ok(set) = PatternSet::from_toml_str(&text, "p") else {
            // Only repeated offsets may be rejected.
            prop_assert!(nx * sx >= 2 * square || ny * sy >= 2 * square);
            return Ok(());
        };
        let p2 = 2 * square;
        let mut every = true;
        for y in 0..p2 {
            for x in 0..p2 {
                let states: Vec<u8> = set.patterns.iter().map(|p| p.drive_value(x, y, &set.gamma)).collect();
                every &= states.contains(&255) && states.contains(&0);
            }
        }
        prop_assert_eq!(set.coverage()[0].every_pixel_lit_and_dark, Some(every));
    }

    #[test]
    fn stripe_coverage_flag_matches_rasters(
        period in 2u32..24,
        width_frac in 0.0f64..1.0,
        shifts in 1u32..8,
        step in proptest::option::of(1u32..8),
    ) {
        let width = 1 + ((f64::from(period - 1) * width_frac) as u32).min(period - 2);
        let step_line = step.map(|s| format!("step_px = {s}\n")).unwrap_or_default();
        let text = format!(
            "name = \"p\"\n[[group]]\nkind = \"stripes\"\norientation = \"vertical\"\n\
             width_px = {width}\nperiod_px = {period}\nshifts = {shifts}\n{step_line}"
        );
        let Ok(set) = PatternSet::from_toml_str(&text, "p") else { return Ok(()); };
        let r = &set.coverage()[0];
        let mut every = true;
        for x in 0..period {
            let states: Vec<u8> = set.patterns.iter().map(|p| p.drive_value(x, 0, &set.gamma)).collect();
            every &= states.contains(&255) && states.contains(&0);
        }
        prop_assert_eq!(r.every_pixel_lit_and_dark, Some(every));
        prop_assert_eq!(r.covers_period, every);
        // α is exact over one period.
        let frac = set.patterns[0].raster_lit_fraction(period * 3, 2, &set.gamma);
        prop_assert_eq!(frac, f64::from(width) / f64::from(period));
        prop_assert_eq!(set.patterns[0].lit_fraction(), frac);
    }
}

#[test]
fn span_preserving_parse_agrees_with_serde() {
    // `parse_spec` reads groups by hand for better errors; the derived serde path (used when a
    // spec is embedded in another config) must read the same files the same way.
    for &name in PatternSet::shipped_names() {
        let text = PatternSet::shipped_toml(name).unwrap();
        let by_hand = parse_spec(text, name).unwrap();
        let by_serde: PatternSetSpec = toml::from_str(text).unwrap();
        assert_eq!(by_hand, by_serde, "{name}");
    }
}

#[test]
fn settings_structs_validate() {
    PatternSetSpec::default().validate().unwrap();
    CheckerSpec::default().validate().unwrap();
    StripesSpec::default().validate().unwrap();
    SinusoidSpec::default().validate().unwrap();
    LineSpec::default().validate().unwrap();
    FlatSpec::default().validate().unwrap();
    let e = StripesSpec {
        width_px: 0,
        ..StripesSpec::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("stripes") && e.contains("`width_px` = 0"), "{e}");
    let e = SinusoidSpec {
        phases: 1,
        ..SinusoidSpec::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("`phases` = 1"), "{e}");
}

#[test]
fn image_and_mask_views() {
    let set = PatternSet::shipped("stripes-vertical").unwrap();
    let p = &set.patterns[1]; // offset 2: lit columns 2..10 of each 16
    let img = p.render_image(20, 3, &set.gamma).unwrap();
    assert_eq!(img.shape(), (20, 3, 1));
    assert_eq!(img.get(1, 2, 0), Some(0.0));
    assert_eq!(img.get(2, 2, 0), Some(1.0));
    assert_eq!(img.get(9, 0, 0), Some(1.0));
    assert_eq!(img.get(10, 0, 0), Some(0.0));
    assert_eq!(img.get(18, 0, 0), Some(1.0));
    let mask = p.lit_mask(20, 3, &set.gamma);
    assert_eq!(mask.count(), 3 * (8 + 2));
    assert!(p.render_image(0, 3, &set.gamma).is_err());
    let line = PatternSet::shipped("profile-line").unwrap();
    let neg = PatternSet::from_toml_str(
        "name = \"n\"\n[[group]]\nkind = \"line\"\norientation = \"horizontal\"\nwidth_px = 1\nposition_px = -0.0\n",
        "n",
    )
    .unwrap();
    assert_eq!(neg.patterns[0].name, "line-h-w1-y0");
    assert_eq!(line.patterns[2].name, "line-v-w2-x384");
}

/// Regression: `shifts = [5, 5, 5]` was read as `[5, 5]` (and `step_px` likewise).
#[test]
fn a_shift_pair_of_three_numbers_is_refused() {
    for (key, value) in [("shifts", "[5, 5, 5]"), ("step_px", "[1]")] {
        let extra = if key == "step_px" {
            "shifts = [5, 5]\n"
        } else {
            ""
        };
        let text = format!(
            "name = \"x\"\n[[group]]\nkind = \"checker\"\nsquare_px = 8\n{extra}{key} = {value}\n"
        );
        let e = PatternSet::from_toml_str(&text, "t.toml").unwrap_err();
        assert!(e.to_string().contains("length 2"), "{key}: {e}");
    }
}

/// Regression (found by tests/fuzz_readers.rs): a frame count from a typo or a corrupt file
/// (`phases = 4294967295`) made the set try to build every frame and abort the process on the
/// allocation; every count over the cap is refused, naming the key, before anything is built.
#[test]
fn a_set_of_more_frames_than_the_cap_is_refused_before_it_is_built() {
    let cases = [
        (
            "[[group]]\nkind = \"sinusoid\"\norientation = \"vertical\"\nperiod_px = 16\nphases = 4294967295\n",
            "phases",
        ),
        (
            "[[group]]\nkind = \"checker\"\nsquare_px = 1000000\nshifts = [100000, 100000]\n",
            "shifts",
        ),
        (
            "[[group]]\nkind = \"stripes\"\norientation = \"vertical\"\nperiod_px = 16\nwidth_px = 8\nshifts = 4294967295\n",
            "shifts",
        ),
        (
            "[[group]]\nkind = \"checker\"\nsquare_px = 64\nshifts = [64, 64]\n\
             [[group]]\nkind = \"checker\"\nsquare_px = 32\nshifts = [64, 64]\n",
            "group",
        ),
    ];
    for (groups, key) in cases {
        let text = format!("name = \"big\"\n{groups}");
        let e = PatternSet::from_toml_str(&text, "big.toml").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(&format!("`{key}`")), "{msg}");
        assert!(msg.contains("at most 4096 frames"), "{msg}");
    }
    let at_cap =
        "name = \"cap\"\n[[group]]\nkind = \"checker\"\nsquare_px = 64\nshifts = [64, 64]\n";
    assert_eq!(
        PatternSet::from_toml_str(at_cap, "cap.toml")
            .unwrap()
            .patterns
            .len(),
        4096
    );
}
