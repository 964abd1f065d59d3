//! End-to-end tests of `skinrig fit --profile`: a forward-model profile is fitted and its
//! parameters come back in fit.json; fit.svg is written; bad input names the file or flag.

mod common;
use common::*;
use skinrig::fit::bench::{
    box_gaussian_lsf, synthetic_measured_line, synthetic_profile, uniform_positions, Truth,
};
use skinrig::fit::Geometry;
use skinrig::model::convolved::LineSpread;
use skinrig::model::{Boundary, PatternKind, SeparationResponse};

#[test]
fn fit_recovers_a_forward_model_profile_and_writes_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let truth = Truth::skin();
    let pos = uniform_positions(8.0, 48);
    let (p, totals) =
        synthetic_profile(&truth, Boundary::Classical, Geometry::Line, &pos, None).unwrap();
    let csv = dir.path().join("profile.csv");
    std::fs::write(&csv, p.to_csv()).unwrap();
    let out_dir = dir.path().join("out");
    let (d, i) = (totals.r_direct.to_string(), totals.r_indirect.to_string());
    let o = run(&[
        "fit",
        "--profile",
        csv.to_str().unwrap(),
        "--direct",
        &d,
        "--indirect",
        &i,
        "--eta",
        "1.4",
        "--period-mm",
        "2.5",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let file = std::fs::read_to_string(out_dir.join("fit.json")).unwrap();
    let written: serde_json::Value = serde_json::from_str(&file).unwrap();
    assert_eq!(printed, written);
    assert_eq!(written["layers_from"], "refined");
    assert_eq!(written["period_mm"], 2.5);
    let rel = |v: &serde_json::Value, t: f64| (v.as_f64().unwrap() - t).abs() / t;
    assert!(
        rel(&written["layer1"]["sigma_a_per_mm"], 0.3) < 0.01,
        "{file}"
    );
    assert!(rel(&written["layer1"]["sigma_s_prime_per_mm"], 4.0) < 0.01);
    assert!(rel(&written["layer2"]["sigma_a_per_mm"], 0.03) < 0.01);
    assert!(rel(&written["layer2"]["sigma_s_prime_per_mm"], 1.5) < 0.01);
    let svg = std::fs::read_to_string(out_dir.join("fit.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("refined two-layer"));
}

#[test]
fn bad_input_names_the_file_or_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.csv");
    let o = run(&[
        "fit",
        "--profile",
        missing.to_str().unwrap(),
        "--direct",
        "0.2",
        "--indirect",
        "0.1",
        "--eta",
        "1.4",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nope.csv"), "{}", stderr(&o));

    let csv = dir.path().join("p.csv");
    std::fs::write(&csv, "x_mm,L\n0,1\n1,0.5\n2,0.2\n3,0.1\n4,0.05\n5,0.02\n").unwrap();
    let base = |extra: &[&str]| {
        let mut a = vec!["fit", "--profile", csv.to_str().unwrap(), "--eta", "1.4"];
        a.extend_from_slice(extra);
        run(&a)
    };
    let o = base(&[
        "--direct",
        "0.2",
        "--indirect",
        "0.1",
        "--geometry",
        "point",
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("--geometry point") && e.contains("p.csv"), "{e}");
    let o = base(&["--direct", "1.2", "--indirect", "0.1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("r_direct"), "{}", stderr(&o));
    let o = base(&[
        "--direct",
        "0.2",
        "--indirect",
        "0.1",
        "--far-region",
        "outer:2",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("far_region"), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"));

    let o = run(&["fit", "--help"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("--far-region"));
}

#[test]
fn fit_with_an_lsf_and_a_checker_split_recovers_the_layers() {
    let dir = tempfile::tempdir().unwrap();
    let truth = Truth::skin();
    let (lx, lv) = box_gaussian_lsf(0.1, 0.04, 0.01);
    let mut lsf_csv = String::from("x_mm,L\n");
    for (x, v) in lx.iter().zip(&lv) {
        // Unnormalised, with a slightly negative noisy tail the reader must clip.
        let v = if v.abs() < 1e-6 { -2e-5 } else { 7.0 * v };
        lsf_csv.push_str(&format!("{x:e},{v:e}\n"));
    }
    let lsf_path = dir.path().join("lsf-G.csv");
    std::fs::write(&lsf_path, &lsf_csv).unwrap();
    let lsf = LineSpread::from_samples(&lx, &lv, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
    let resp = SeparationResponse::new(PatternKind::Checker, 2.0).unwrap();
    let pos = uniform_positions(8.0, 48);
    let (p, totals) = synthetic_measured_line(
        &truth,
        Boundary::Classical,
        &pos,
        Some(&lsf),
        Some(&resp),
        None,
    )
    .unwrap();
    let csv = dir.path().join("profile.csv");
    std::fs::write(&csv, p.to_csv()).unwrap();
    let (d, i) = (totals.r_direct.to_string(), totals.r_indirect.to_string());
    let args = |pattern: &'static str| {
        vec![
            "fit".to_string(),
            "--profile".into(),
            csv.to_str().unwrap().into(),
            "--direct".into(),
            d.clone(),
            "--indirect".into(),
            i.clone(),
            "--eta".into(),
            "1.4".into(),
            "--lsf".into(),
            lsf_path.to_str().unwrap().into(),
            "--pattern".into(),
            pattern.into(),
            "--period-mm".into(),
            "2".into(),
        ]
    };
    let a = args("checker");
    let o = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["layers_from"], "refined");
    let inputs = &j["refined"]["inputs"];
    assert_eq!(inputs["constraint"], "checker");
    assert_eq!(inputs["period_mm"], 2.0);
    assert_eq!(inputs["lsf"], true);
    assert_eq!(inputs["exclude_mean_free_paths"], 0.0);
    let rel = |v: &serde_json::Value, t: f64| (v.as_f64().unwrap() - t).abs() / t;
    for (layer, key, want) in [
        ("layer1", "sigma_a_per_mm", 0.3),
        ("layer1", "sigma_s_prime_per_mm", 4.0),
        ("layer2", "sigma_a_per_mm", 0.03),
        ("layer2", "sigma_s_prime_per_mm", 1.5),
    ] {
        assert!(
            rel(&j[layer][key], want) < 0.01,
            "{layer}.{key}: {}",
            j[layer][key]
        );
    }
    // --shifts: the split as a rig's max/min makes it (5 × 5 equal shifts, the LSF's blur).
    let offsets: Vec<[f64; 2]> = (0..25)
        .map(|i| [(i % 5) as f64 / 5.0, (i / 5) as f64 / 5.0])
        .collect();
    let sampled = SeparationResponse::sampled(PatternKind::Checker, 2.0, &offsets, |k| {
        lsf.blur_transform(k, 0.0)
    })
    .unwrap();
    let (ps, ts) = synthetic_measured_line(
        &truth,
        Boundary::Classical,
        &pos,
        Some(&lsf),
        Some(&sampled),
        None,
    )
    .unwrap();
    // The same layers give less direct light through the shifts and the blur.
    assert!(
        ts.r_direct < totals.r_direct,
        "{} vs {}",
        ts.r_direct,
        totals.r_direct
    );
    let scsv = dir.path().join("profile-sampled.csv");
    std::fs::write(&scsv, ps.to_csv()).unwrap();
    let mut a = args("checker");
    a[2] = scsv.to_str().unwrap().into();
    a[4] = ts.r_direct.to_string();
    a[6] = ts.r_indirect.to_string();
    a.extend(["--shifts".to_string(), "5".into()]);
    let o = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["refined"]["inputs"]["shifts"], 25);
    for (layer, key, want) in [
        ("layer1", "sigma_a_per_mm", 0.3),
        ("layer1", "sigma_s_prime_per_mm", 4.0),
        ("layer2", "sigma_a_per_mm", 0.03),
        ("layer2", "sigma_s_prime_per_mm", 1.5),
    ] {
        assert!(
            rel(&j[layer][key], want) < 0.01,
            "--shifts: {layer}.{key}: {}",
            j[layer][key]
        );
    }

    // `total` keeps R1 = R_direct and records it.
    let a = args("total");
    let o = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["refined"]["inputs"]["constraint"], "total");

    // --pattern without --period-mm, and an LSF with a point profile, are refused by name.
    let o = run(&[
        "fit",
        "--profile",
        csv.to_str().unwrap(),
        "--direct",
        &d,
        "--indirect",
        &i,
        "--eta",
        "1.4",
        "--pattern",
        "checker",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--period-mm"), "{}", stderr(&o));
    let (pp, pt) =
        synthetic_profile(&truth, Boundary::Classical, Geometry::Point, &pos, None).unwrap();
    let pcsv = dir.path().join("point.csv");
    std::fs::write(&pcsv, pp.to_csv()).unwrap();
    let (pd, pi) = (pt.r_direct.to_string(), pt.r_indirect.to_string());
    let o = run(&[
        "fit",
        "--profile",
        pcsv.to_str().unwrap(),
        "--direct",
        &pd,
        "--indirect",
        &pi,
        "--eta",
        "1.4",
        "--lsf",
        lsf_path.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("line profiles only"), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"));
}

/// `bench fit --lsf-rms-mm W --pattern P --period-mm X`: the header names the LSF (its RMS as
/// windowed) and the split, the table has the seed and refined rows; without the flags there is
/// no `inputs` line (the plain benchmark's output); bad combinations are refused by flag.
#[test]
fn bench_fit_with_an_lsf_and_a_pattern_says_what_it_used() {
    let o = run(&[
        "bench",
        "fit",
        "--seeds",
        "1",
        "--samples",
        "32",
        "--far-regions",
        "outer:0.6667",
        "--lsf-rms-mm",
        "0.05",
        "--pattern",
        "checker",
        "--period-mm",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let inputs = out
        .lines()
        .find(|l| l.starts_with("# inputs: "))
        .unwrap_or_else(|| panic!("no inputs line:\n{out}"));
    assert!(
        inputs.contains("LSF: Gaussian, RMS 0.05 mm")
            && inputs.contains("forward model ∗ LSF")
            && inputs.contains("checker split at P = 2 mm"),
        "{inputs}"
    );
    let rows: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("outer:0.6667"))
        .collect();
    assert_eq!(rows.len(), 2, "{out}");
    assert!(
        rows[0].contains(" seed ") && rows[1].contains(" refined "),
        "{out}"
    );
    assert!(
        rows[1].contains("1/1"),
        "the refinement did not converge:\n{out}"
    );
    // The seed, which takes R1 = R_direct, has no valid estimate under the split: the row says
    // so instead of printing zero bias (regression: it printed +0.00% ±0.00).
    assert!(
        rows[0].contains(" 0/1 ")
            && rows[0].contains("no valid fit")
            && !rows[0].contains("+0.00% ±0.00"),
        "{out}"
    );

    // LSF only: the totals line says `total`.
    let o = run(&[
        "bench",
        "fit",
        "--seeds",
        "1",
        "--samples",
        "16",
        "--far-regions",
        "outer:0.6667",
        "--no-refine",
        "--lsf-rms-mm",
        "0.1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("RMS 0.1 mm") && stdout(&o).contains("totals: total (R1 = R_direct)"),
        "{}",
        stdout(&o)
    );

    // Without the flags: no inputs line.
    let o = run(&[
        "bench",
        "fit",
        "--seeds",
        "1",
        "--samples",
        "16",
        "--far-regions",
        "outer:0.6667",
        "--no-refine",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stdout(&o).contains("# inputs"), "{}", stdout(&o));

    let bad = |extra: &[&str], needle: &str| {
        let mut a = vec!["bench", "fit", "--seeds", "1", "--samples", "16"];
        a.extend_from_slice(extra);
        assert_clean_failure(&run(&a), &[needle]);
    };
    bad(&["--pattern", "checker"], "--period-mm");
    bad(
        &["--geometry", "point", "--lsf-rms-mm", "0.05"],
        "line profiles only",
    );
    bad(&["--lsf-rms-mm", "0"], "--lsf-rms-mm");
    bad(&["--pattern", "stripes", "--period-mm=-1"], "--period-mm");
}

/// `fit --profile --lsf --out`: fit.svg draws the refined model through the LSF and the
/// unblurred model beside it, and names both.
#[test]
fn fit_svg_with_an_lsf_names_both_refined_curves() {
    let dir = tempfile::tempdir().unwrap();
    let truth = Truth::skin();
    let (lx, lv) = box_gaussian_lsf(0.1, 0.04, 0.01);
    let mut lsf_csv = String::from("x_mm,L\n");
    for (x, v) in lx.iter().zip(&lv) {
        lsf_csv.push_str(&format!("{x:e},{v:e}\n"));
    }
    let lsf_path = dir.path().join("lsf-G.csv");
    std::fs::write(&lsf_path, &lsf_csv).unwrap();
    let lsf = LineSpread::from_samples(&lx, &lv, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
    let pos = uniform_positions(8.0, 48);
    let (p, totals) =
        synthetic_measured_line(&truth, Boundary::Classical, &pos, Some(&lsf), None, None).unwrap();
    let csv = dir.path().join("profile.csv");
    std::fs::write(&csv, p.to_csv()).unwrap();
    let out_dir = dir.path().join("out");
    let (d, i) = (totals.r_direct.to_string(), totals.r_indirect.to_string());
    let o = run(&[
        "fit",
        "--profile",
        csv.to_str().unwrap(),
        "--direct",
        &d,
        "--indirect",
        &i,
        "--eta",
        "1.4",
        "--lsf",
        lsf_path.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let svg = std::fs::read_to_string(out_dir.join("fit.svg")).unwrap();
    for needle in [
        ">refined two-layer ∗ LSF<",
        ">refined, no blur<",
        r#"data-curve="refined" d="M"#,
        r#"data-curve="refined-no-blur" d="M"#,
    ] {
        assert!(svg.contains(needle), "fit.svg lacks {needle}");
    }
}

/// `skinrig bench session` runs phantom sessions per bracket and scores each fit against the
/// simulated skin's truth; a bracket whose every session fails (640 ms alone saturates the
/// line's peak) is a row of its own with the first error, not an abort.
#[test]
fn bench_session_scores_each_bracket_and_reports_one_that_saturates() {
    let dir = tempfile::tempdir().unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/sim-phantom.toml");
    let o = run(&[
        "bench",
        "session",
        "--config",
        config,
        "--seeds",
        "1",
        "--brackets",
        "640000;10000,640000",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("# failed: bracket [640000.0] µs, seed 1")
            && out.contains("saturated in every exposure"),
        "{out}"
    );
    let failed = out.lines().find(|l| l.starts_with("640 ")).expect(&out);
    assert!(
        failed.contains("session failed") && failed.contains("0/1"),
        "{failed}"
    );
    // The two-exposure bracket: one row per channel, each a valid fit whose σ's1 (the best
    // determined parameter) is within a few percent of the truth.
    let rows: Vec<&str> = out
        .lines()
        .skip_while(|l| !l.starts_with("10, 640"))
        .take(3)
        .collect();
    assert_eq!(rows.len(), 3, "{out}");
    for row in rows {
        let cells: Vec<&str> = row.split_whitespace().collect();
        let s1 = cells
            .iter()
            .filter(|c| c.ends_with('%'))
            .nth(1)
            .expect(row)
            .trim_end_matches('%')
            .parse::<f64>()
            .expect(row);
        assert!(s1.abs() < 5.0, "{row}");
        assert!(row.contains("1/1"), "{row}");
    }
    // --out keeps the sessions, with the refit's fit.json beside each.
    assert!(dir.path().join("b1-s1/fit.json").is_file());
    assert!(dir.path().join("b1-s1/manifest.json").is_file());
}

/// A fit that runs but finds no estimate prints and writes fit.json and exits 2: not 0, which
/// scripts would take for an estimate, nor 1, an error that wrote nothing.
#[test]
fn a_fit_without_an_estimate_writes_its_report_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let pos = uniform_positions(8.0, 48);
    let (p, _) = synthetic_profile(
        &Truth::skin(),
        Boundary::Classical,
        Geometry::Line,
        &pos,
        None,
    )
    .unwrap();
    let csv = dir.path().join("profile.csv");
    std::fs::write(&csv, p.to_csv()).unwrap();
    let out_dir = dir.path().join("out");
    // Almost all of the light indirect behind a top layer that reflects 2 %: more than any
    // 0.5 mm slab with that R1 transmits (the seed's R_ind(1 − R1) <= T1² fails).
    let o = run(&[
        "fit",
        "--profile",
        csv.to_str().unwrap(),
        "--direct",
        "0.02",
        "--indirect",
        "0.97",
        "--eta",
        "1.4",
        "--no-refine",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("fit.json")).unwrap()).unwrap();
    assert_eq!(printed, written);
    assert_eq!(written["layers_from"], "none");
    let err = stderr(&o);
    assert!(
        err.contains("no estimate for") && err.contains("profile.csv"),
        "{err}"
    );
}

/// Regression: `fit --session S` replaced S's fit.json with no trace of the old one. A refit
/// in place keeps every file of the fit it replaces in `previous/<n>/`, recorded in the
/// manifest's `superseded` and the new fit.json's `previous`, and touches nothing else; a
/// refit into another folder needs a new or empty one.
#[test]
fn fit_session_in_place_keeps_the_fit_it_replaces_and_records_it() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("s.toml");
    let base = skinrig::session::config::DEFAULT_CONFIG_TOML;
    let text = base.replace(
        "[fit]\nenabled = true\nrefine = true",
        "[fit]\nenabled = true\nrefine = false",
    );
    assert_ne!(text, base, "config/sim.toml's [fit] table changed shape");
    std::fs::write(&cfg, text).unwrap();
    let dir = t.path().join("s");
    let d = dir.to_str().unwrap();
    let o = run(&[
        "session",
        "--quiet",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        d,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let refit = |extra: &[&str]| {
        let mut args = vec!["fit", "--session", d, "--no-refine"];
        args.extend_from_slice(extra);
        run(&args)
    };
    let json = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };

    let mut want: Vec<String> = Vec::new();
    for round in 1..=2 {
        let before = folder_files(&dir);
        let fit_files: Vec<String> = before
            .keys()
            .filter(|k| !k.contains('/'))
            .filter(|k| {
                *k == "fit.json"
                    || k.starts_with("maps")
                    || (k.starts_with("fit-") && k.ends_with(".svg"))
            })
            .cloned()
            .collect();
        assert!(
            fit_files.iter().any(|f| f == "fit.json") && fit_files.len() > 1,
            "{fit_files:?}"
        );
        let o = refit(&[]);
        assert!(matches!(o.status.code(), Some(0 | 2)), "{}", stderr(&o));

        let kept = format!("previous/{round}");
        let after = folder_files(&dir);
        for f in &fit_files {
            assert_eq!(
                after.get(&format!("{kept}/{f}")),
                Some(&before[f]),
                "round {round}: {f} was not kept unchanged in {kept}"
            );
        }
        for (k, v) in &before {
            if !fit_files.contains(k) && k != "manifest.json" {
                assert_eq!(after.get(k), Some(v), "round {round}: {k} changed");
            }
        }
        assert_eq!(json(&dir.join("fit.json"))["previous"], kept.as_str());
        let m = json(&dir.join("manifest.json"));
        let rec = &m["superseded"][round - 1];
        assert_eq!(rec["kept_in"], kept.as_str(), "{m}");
        assert_eq!(rec["by"], "fit --session");
        assert_eq!(rec["files"], serde_json::json!(fit_files));
        want = fit_files;
    }
    assert_eq!(
        json(&dir.join("manifest.json"))["superseded"]
            .as_array()
            .unwrap()
            .len(),
        2
    );

    // Another --out that holds files (the config) is refused; an empty one takes the refit.
    let o = refit(&["--out", t.path().to_str().unwrap()]);
    assert_clean_failure(&o, &["already holds files", t.path().to_str().unwrap()]);
    let other = t.path().join("refit");
    let o = refit(&["--out", other.to_str().unwrap()]);
    assert!(matches!(o.status.code(), Some(0 | 2)), "{}", stderr(&o));
    assert!(other.join("fit.json").is_file());
    assert!(json(&other.join("fit.json")).get("previous").is_none());
    assert!(
        want.iter().all(|f| dir.join(f).is_file()),
        "the session's own fit stays"
    );
}

/// `tests/data/mc-epi-skin1-red-line.csv` is the in-project Monte Carlo's line profile of
/// epi/Skin1 (red) at g = 0.9, η = 1.4: `skinrig model profile --model mc --sigma-a-per-mm 0.3
/// --sigma-s-prime-per-mm 4.0 --eta 1.4 --thickness-mm 0.5 --layer2-sigma-a-per-mm 0.032
/// --layer2-sigma-s-prime-per-mm 0.74 --geometry line --r-mm 0.05:7.95:0.1 --photons 200000
/// --seed 1000`; R1 = 0.23796 and R = 0.31079 from `skinrig model table check` with the same
/// photons and seed. The truth is transport, not a diffusion model.
#[test]
fn the_transport_stage_follows_the_diffusion_stages_and_recovers_monte_carlo_layers() {
    let table = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/transport/skin-g0.9-eta1.4.bin"
    );
    let csv = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/mc-epi-skin1-red-line.csv"
    );
    let o = run(&[
        "fit",
        "--profile",
        csv,
        "--direct",
        "0.23796",
        "--indirect",
        "0.07283",
        "--eta",
        "1.4",
        "--thickness-mm",
        "0.5",
        "--boundary",
        "partial-current",
        "--transport-table",
        table,
        "--bin-mm",
        "0.1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // Stage order: the seed's three, the diffusion refinement, the transport stage; the
    // estimate is the transport stage's.
    let seed: Vec<&str> = j["seed"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(seed, ["far_dipole", "near_slab", "refit_dipole"]);
    assert_eq!(j["refined"]["stage"]["stage"], "refined");
    assert_eq!(j["transport"]["stage"]["stage"], "transport");
    assert_eq!(j["transport"]["valid"], true, "{}", j["transport"]);
    assert_eq!(j["layers_from"], "transport");
    assert!(j["transport"]["stage"]["cost"]
        .as_f64()
        .unwrap()
        .is_finite());
    assert!(j["transport"]["stage"]["stop"]["converged"].is_string());
    let err = |layer: &serde_json::Value, key: &str, t: f64| {
        (layer[key].as_f64().unwrap() / t - 1.0).abs()
    };
    let (l1, l2) = (&j["layer1"], &j["layer2"]);
    // Measured: +5.5 %, +1.4 %, −13.7 %, +10.6 % (docs/transport.md); the diffusion
    // refinement on the same profile: +14.1 %, +4.1 %, −55.1 %, +40.4 %.
    assert!(err(l1, "sigma_a_per_mm", 0.3) < 0.07, "{l1}");
    assert!(err(l1, "sigma_s_prime_per_mm", 4.0) < 0.03, "{l1}");
    assert!(err(l2, "sigma_a_per_mm", 0.032) < 0.16, "{l2}");
    assert!(err(l2, "sigma_s_prime_per_mm", 0.74) < 0.13, "{l2}");
    let r = &j["refined"]["layer2"];
    assert!(
        err(r, "sigma_a_per_mm", 0.032) > 0.3,
        "the diffusion stage is the worse: {r}"
    );
    // A table for another medium is refused by name.
    let o = run(&[
        "fit",
        "--profile",
        csv,
        "--direct",
        "0.23796",
        "--indirect",
        "0.07283",
        "--eta",
        "1.33",
        "--transport-table",
        table,
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("eta"), "{}", stderr(&o));
}
