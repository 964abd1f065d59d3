//! The V4L2 backend against a real kernel driver: `scripts/vivid-guest` boots Debian's kernel
//! in a QEMU guest with the `vivid` test driver and runs the `skinrig` CLI there as a user
//! would (`skinrig cameras`, `skinrig camera test v4l2:/dev/video0 ...`, see
//! `scripts/vivid-guest.d/tests.sh`); this test asserts on every JSON report it brings back.
//!
//! It needs `qemu-system-x86`, `busybox-static`, `cpio`, `kmod`, `v4l-utils` and Debian's
//! package lists (the kernel package is fetched with `apt-get download` and cached under
//! `target/vivid-guest/`, or `SKINRIG_VIVID_CACHE`). When the guest cannot start — a tool is
//! missing, the download fails, the guest does not boot or writes no result — the test FAILS
//! and says why: it never passes without having run. See docs/v4l2.md.

#![cfg(feature = "v4l2")]

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the guest once; returns the share folder with `reports/` and `results`, or why the
/// guest run failed (with the script's own message).
fn run_guest(out: &Path) -> Result<(), String> {
    let script = repo().join("scripts/vivid-guest");
    let mut cmd = Command::new(&script);
    cmd.arg("--out").arg(out).arg(env!("CARGO_BIN_EXE_skinrig"));
    if std::env::var_os("SKINRIG_VIVID_CACHE").is_none() {
        // Beside the test's own scratch folder: target/vivid-guest, whatever the target dir.
        let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        let cache = tmp
            .parent()
            .map_or(tmp.join("vivid-guest"), |t| t.join("vivid-guest"));
        cmd.env("SKINRIG_VIVID_CACHE", cache);
    }
    let output = cmd
        .output()
        .map_err(|e| format!("cannot run {}: {e}", script.display()))?;
    let stderr = String::from_utf8_lossy(&output.stderr);
    eprintln!("{stderr}");
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "scripts/vivid-guest failed ({}):\n{}",
            output.status,
            stderr
                .lines()
                .rev()
                .take(40)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect::<Vec<_>>()
                .join("\n")
        ))
    }
}

struct Reports {
    dir: PathBuf,
}

impl Reports {
    fn json(&self, name: &str) -> Result<Value, String> {
        let path = self.dir.join(format!("{name}.json"));
        let text = fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_str(&text)
            .map_err(|e| format!("{}: not JSON ({e}): {text:.400}", path.display()))
    }
    fn text(&self, name: &str) -> String {
        fs::read_to_string(self.dir.join(name)).unwrap_or_default()
    }
    fn rc(&self, name: &str) -> Option<i32> {
        self.text(&format!("{name}.rc")).trim().parse().ok()
    }
}

/// Checks collect their failures here instead of stopping at the first.
#[derive(Default)]
struct Failures(Vec<String>);

impl Failures {
    fn check(&mut self, case: &str, ok: bool, what: impl FnOnce() -> String) {
        if !ok {
            self.0.push(format!("{case}: {}", what()));
        }
    }
    fn result(&mut self, case: &str, r: Result<(), String>) {
        if let Err(e) = r {
            self.0.push(format!("{case}: {e}"));
        }
    }
}

fn setting<'a>(report: &'a Value, name: &str) -> Option<&'a Value> {
    report["accepted"]["settings"]
        .as_array()?
        .iter()
        .find(|s| s["name"] == name)
}

fn accepted_of(report: &Value, name: &str) -> Option<String> {
    setting(report, name)?["accepted"]
        .as_str()
        .map(str::to_string)
}

fn sequences(report: &Value) -> Vec<u64> {
    report["frames"]
        .as_array()
        .map(|f| f.iter().filter_map(|r| r["sequence"].as_u64()).collect())
        .unwrap_or_default()
}

fn starts(report: &Value) -> Vec<u64> {
    report["frames"]
        .as_array()
        .map(|f| {
            f.iter()
                .filter_map(|r| r["exposure_start_ns"].as_u64())
                .collect()
        })
        .unwrap_or_default()
}

fn strictly_increasing(v: &[u64]) -> bool {
    v.windows(2).all(|w| w[1] > w[0])
}

fn num(report: &Value, key: &str) -> u64 {
    report[key].as_u64().unwrap_or(u64::MAX)
}

/// `Width/Height      : 640/480` in v4l2-ctl's output.
fn v4l2ctl_size(text: &str) -> Option<(u64, u64)> {
    let line = text.lines().find(|l| l.contains("Width/Height"))?;
    let (w, h) = line.split(':').nth(1)?.trim().split_once('/')?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

fn check_cameras(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let list = r.json("cameras")?;
    let v4l2 = list
        .as_array()
        .and_then(|b| b.iter().find(|b| b["backend"] == "v4l2"))
        .ok_or("no v4l2 backend in the listing")?;
    f.check("cameras", v4l2["built"] == true, || "v4l2 not built".into());
    let dev = v4l2["devices"]
        .as_array()
        .and_then(|d| d.iter().find(|d| d["path"] == "/dev/video0"))
        .ok_or_else(|| format!("/dev/video0 not listed: {v4l2:.600}"))?;
    f.check("cameras", dev["driver"] == "vivid", || {
        format!("driver {}", dev["driver"])
    });
    f.check("cameras", dev["usable"] == true, || "not usable".into());
    f.check("cameras", dev.get("error").is_none(), || {
        format!("error {}", dev["error"])
    });
    let formats = dev["formats"].as_array().cloned().unwrap_or_default();
    let fmt = |cc: &str| formats.iter().find(|x| x["fourcc"] == cc).cloned();
    match fmt("YUYV") {
        Some(yuyv) => {
            let s640 = yuyv["sizes"].as_array().and_then(|s| {
                s.iter()
                    .find(|s| s["width"] == 640 && s["height"] == 480)
                    .cloned()
            });
            let has25 = s640.as_ref().is_some_and(|s| {
                s["intervals"].as_array().is_some_and(|i| {
                    i.iter()
                        .any(|i| i["numerator"] == 1 && i["denominator"] == 25)
                })
            });
            f.check("cameras", has25, || {
                format!("YUYV 640x480 lacks 1/25 s: {s640:?}")
            });
            f.check("cameras", yuyv["supported"] == true, || {
                "YUYV not supported".into()
            });
        }
        None => f.0.push("cameras: no YUYV format".into()),
    }
    f.check(
        "cameras",
        fmt("GREY").is_some() && fmt("Y16").is_some(),
        || "GREY or Y16 missing".into(),
    );
    f.check("cameras", formats.len() > 40, || {
        format!("only {} formats", formats.len())
    });
    let controls = dev["controls"].as_array().cloned().unwrap_or_default();
    let ctl = |name: &str| controls.iter().find(|c| c["name"] == name).cloned();
    match (ctl("gain_automatic"), ctl("gain")) {
        (Some(a), Some(g)) => {
            f.check(
                "cameras",
                a["type"] == "bool" && a["id"] == 0x0098_0912,
                || format!("{a}"),
            );
            f.check(
                "cameras",
                g["type"] == "int"
                    && g["id"] == 0x0098_0913
                    && g["minimum"] == 0
                    && g["maximum"] == 255,
                || format!("{g}"),
            );
        }
        other => {
            f.0.push(format!("cameras: gain controls missing: {other:?}"))
        }
    }
    // vivid has no exposure control at all; the listing must not invent one.
    let exposure = controls.iter().find(|c| {
        matches!(
            c["id"].as_u64(),
            Some(0x009a_0901 | 0x009a_0902 | 0x0098_0911)
        ) || c["name"].as_str().is_some_and(|n| n.contains("exposure"))
    });
    f.check("cameras", exposure.is_none(), || {
        format!("an exposure control listed: {exposure:?}")
    });
    // Types the v4l crate's query_controls panics on are listed, described and not read.
    for (name, kind) in [
        ("integer_64_bits", "int64"),
        ("string", "string"),
        ("area", "area"),
        ("u8_2x3x4x5_array", "u8"),
        ("bitmask", "bitmask"),
        ("integer_menu", "intmenu"),
        ("percentage_of_dropped_buffers", "int"),
        ("disconnect", "button"),
    ] {
        let c = ctl(name);
        f.check(
            "cameras",
            c.as_ref().is_some_and(|c| c["type"] == kind),
            || format!("{name}: expected type {kind}, got {c:?}"),
        );
    }
    let arr = ctl("u8_2x3x4x5_array");
    f.check(
        "cameras",
        arr.as_ref().is_some_and(|c| {
            c["dims"] == serde_json::json!([2, 3, 4, 5]) && c.get("current").is_none()
        }),
        || format!("array control {arr:?}"),
    );
    let i64c = ctl("integer_64_bits");
    f.check(
        "cameras",
        i64c.as_ref().is_some_and(|c| c["current"] == 0),
        || format!("int64 control not read: {i64c:?}"),
    );
    let menu = ctl("menu");
    f.check(
        "cameras",
        menu.as_ref()
            .is_some_and(|m| m["menu"].as_array().is_some_and(|i| i.len() == 3)),
        || format!("menu items: {menu:?}"),
    );
    Ok(())
}

fn check_negotiate(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("negotiate")?;
    let c = "negotiate";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    f.check(c, num(&rep, "frames_received") == 3, || {
        format!("frames {}", rep["frames_received"])
    });
    for (name, want) in [
        ("pixel_format", "YUYV"),
        ("width", "640"),
        ("height", "480"),
        ("frame_rate_hz", "25"),
        ("gain_automatic", "0"),
        ("gain", "77"),
    ] {
        let got = accepted_of(&rep, name);
        f.check(c, got.as_deref() == Some(want), || {
            format!("{name}: accepted {got:?}, expected {want}")
        });
    }
    let gain = setting(&rep, "gain");
    f.check(c, gain.is_some_and(|g| g["requested"] == "77"), || {
        format!("gain {gain:?}")
    });
    let conv = accepted_of(&rep, "conversion").unwrap_or_default();
    f.check(
        c,
        conv.contains("YUYV → RGB") && conv.contains("BT.601") && conv.contains("limited"),
        || format!("conversion {conv:?}"),
    );
    f.check(
        c,
        rep["info"]["channels"] == 3 && rep["info"]["bit_depth"] == 8,
        || format!("info {}", rep["info"]),
    );
    // No exposure control: recorded as missing, and the frame interval reported.
    for name in ["exposure_time_absolute", "auto_exposure"] {
        let s = setting(&rep, name);
        f.check(
            c,
            s.is_some_and(|s| {
                s.get("accepted").is_none()
                    && s["note"]
                        .as_str()
                        .is_some_and(|n| n.contains("no such control"))
            }),
            || format!("{name}: {s:?}"),
        );
    }
    f.check(c, rep["accepted"]["exposure_us"] == 40000.0, || {
        format!("exposure_us {}", rep["accepted"]["exposure_us"])
    });
    // Another program reads the same from the driver afterwards.
    let ctl = r.text("negotiate.v4l2ctl.txt");
    f.check(
        c,
        ctl.contains("gain: 77") && ctl.contains("gain_automatic: 0"),
        || format!("v4l2-ctl: {ctl}"),
    );
    f.check(
        c,
        v4l2ctl_size(&ctl) == Some((640, 480)) && ctl.contains("'YUYV'") && ctl.contains("25.000"),
        || format!("v4l2-ctl: {ctl}"),
    );
    let means: Vec<f64> = rep["frames"]
        .as_array()
        .map(|f| f.iter().filter_map(|r| r["mean_dn"].as_f64()).collect())
        .unwrap_or_default();
    f.check(
        c,
        means.len() == 3 && means.iter().all(|m| (1.0..255.0).contains(m)),
        || format!("mean_dn {means:?}"),
    );
    Ok(())
}

fn check_odd_size(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("odd_size")?;
    let c = "odd_size";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    let ctl = r.text("odd_size.v4l2ctl.txt");
    let driver = v4l2ctl_size(&ctl);
    let (w, h) = (accepted_of(&rep, "width"), accepted_of(&rep, "height"));
    let ours = w
        .as_deref()
        .and_then(|w| w.parse().ok())
        .zip(h.as_deref().and_then(|h| h.parse().ok()));
    f.check(c, ours.is_some() && ours == driver, || {
        format!("accepted {ours:?}, v4l2-ctl reads {driver:?}")
    });
    f.check(c, ours != Some((1000, 700)), || {
        "1000x700 is not a vivid size".into()
    });
    let ws = setting(&rep, "width");
    f.check(
        c,
        ws.is_some_and(|s| {
            s["requested"] == "1000" && s["note"].as_str().is_some_and(|n| n.contains("adjusted"))
        }),
        || format!("width setting {ws:?}"),
    );
    f.check(
        c,
        rep["info"]["width"].as_u64() == ours.map(|o| o.0),
        || format!("info {}", rep["info"]),
    );
    // The frame rate the driver offers at that size, as v4l2-ctl reads it.
    let fps = accepted_of(&rep, "frame_rate_hz").and_then(|v| v.parse::<f64>().ok());
    let ctl_fps = ctl
        .lines()
        .find(|l| l.contains("Frames per second"))
        .and_then(|l| l.split(':').nth(1))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse::<f64>().ok());
    f.check(
        c,
        fps.is_some() && fps == ctl_fps && fps <= Some(25.0),
        || format!("frame rate {fps:?}, v4l2-ctl {ctl_fps:?}"),
    );
    Ok(())
}

/// A clean free-running capture at 10 Hz: `n` frames with consecutive counts, nothing lost,
/// repeated or dropped, stamps increasing ~100 ms apart.
fn check_clean_stream(c: &str, rep: &Value, n: usize, f: &mut Failures) {
    let seq = sequences(rep);
    f.check(c, seq.len() == n, || format!("{} frames", seq.len()));
    f.check(c, seq.windows(2).all(|w| w[1] == w[0] + 1), || {
        format!("not consecutive: {seq:?}")
    });
    for key in ["lost", "duplicates", "dropped"] {
        f.check(c, num(rep, key) == 0, || format!("{key} = {}", rep[key]));
    }
    // The capture loop may count the very first frame stale: it began exposing while the
    // stream started, before the test asked for a frame. Nothing after it may be.
    f.check(c, num(rep, "stale") <= 1, || {
        format!("stale = {}", rep["stale"])
    });
    let t = starts(rep);
    f.check(c, strictly_increasing(&t), || {
        format!("timestamps not increasing: {t:?}")
    });
    if t.len() == n && n > 1 {
        // n - 1 intervals of 100 ms at 10 Hz; the emulated guest's timer jitters per frame,
        // not in sum.
        let mean_ms = (t[n - 1] - t[0]) as f64 / (n - 1) as f64 / 1e6;
        f.check(c, (90.0..110.0).contains(&mean_ms), || {
            format!("mean frame spacing {mean_ms:.2} ms")
        });
    }
}

fn check_freerun(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("freerun")?;
    let c = "freerun";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    check_clean_stream(c, &rep, 20, f);
    f.check(
        c,
        accepted_of(&rep, "pixel_format").as_deref() == Some("GREY"),
        || "format".into(),
    );
    let conv = accepted_of(&rep, "conversion").unwrap_or_default();
    f.check(
        c,
        conv.contains("raw 8-bit") && rep["info"]["channels"] == 1,
        || conv.clone(),
    );
    Ok(())
}

fn check_y16(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("y16")?;
    let c = "y16";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    f.check(
        c,
        rep["info"]["bit_depth"] == 16 && rep["info"]["channels"] == 1,
        || format!("info {}", rep["info"]),
    );
    let means: Vec<f64> = rep["frames"]
        .as_array()
        .map(|f| f.iter().filter_map(|r| r["mean_dn"].as_f64()).collect())
        .unwrap_or_default();
    // Raw 16-bit counts, not scaled to 8 bits.
    f.check(
        c,
        means.len() == 3 && means.iter().all(|m| (256.0..65536.0).contains(m)),
        || format!("mean_dn {means:?}"),
    );
    Ok(())
}

fn check_mjpeg(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("mjpeg")?;
    let c = "mjpeg";
    let err = rep["error"].as_str().unwrap_or_default();
    f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
    f.check(
        c,
        err.contains("MJPG")
            && err.contains("YUYV")
            && err.contains("GREY")
            && err.contains("this backend takes"),
        || format!("error {err:?}"),
    );
    f.check(c, num(&rep, "frames_received") == 0, || {
        "frames received".into()
    });
    Ok(())
}

fn check_drops(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("drops")?;
    let c = "drops";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    let seq = sequences(&rep);
    f.check(c, seq.len() == 30, || format!("{} frames", seq.len()));
    // No wrong frame: every accepted frame is a new one, in order.
    f.check(c, strictly_increasing(&seq), || format!("sequence {seq:?}"));
    f.check(c, strictly_increasing(&starts(&rep)), || {
        "timestamps not increasing".into()
    });
    let lost = num(&rep, "lost");
    f.check(c, lost > 0 && lost != u64::MAX, || {
        format!("lost {lost} with 20 % dropped")
    });
    if let (Some(first), Some(last)) = (seq.first(), seq.last()) {
        // Every gap between accepted frames is a counted loss, or a delivered frame the loop
        // rejected as stale.
        let gaps = last - first + 1 - seq.len() as u64;
        let stale = num(&rep, "stale");
        f.check(c, gaps <= lost.saturating_add(stale), || {
            format!("gaps {gaps} but lost {lost}, stale {stale}: {seq:?}")
        });
    }
    f.check(c, num(&rep, "duplicates") == 0, || {
        format!("duplicates {}", rep["duplicates"])
    });
    let drop = setting(&rep, "percentage_of_dropped_buffers");
    f.check(c, drop.is_some_and(|s| s["accepted"] == "20"), || {
        format!("{drop:?}")
    });
    Ok(())
}

fn check_streamon(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("streamon")?;
    let c = "streamon";
    let err = rep["error"].as_str().unwrap_or_default();
    f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
    f.check(c, err.contains("VIDIOC_STREAMON failed"), || {
        format!("error {err:?}")
    });
    f.check(c, num(&rep, "frames_received") == 0, || {
        "frames received".into()
    });
    // The button was pressed and said so; there is nothing to read back from it.
    let s = setting(&rep, "inject_vidioc_streamon_error");
    f.check(
        c,
        s.is_some_and(|s| {
            s.get("accepted").is_none()
                && s["note"].as_str().is_some_and(|n| n.contains("write-only"))
        }),
        || format!("{s:?}"),
    );
    Ok(())
}

fn check_buf_error(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("buf_error")?;
    let c = "buf_error";
    f.check(c, rep["error"].is_null(), || {
        format!("error: {}", rep["error"])
    });
    let seq = sequences(&rep);
    f.check(c, seq.len() == 30 && strictly_increasing(&seq), || {
        format!("sequence {seq:?}")
    });
    f.check(c, rep["stream"]["error_buffers"] == 1, || {
        format!("stream {}", rep["stream"])
    });
    // The flagged buffer's sequence number is used up: the capture loop sees it as lost.
    f.check(c, num(&rep, "lost") >= 1, || {
        format!("lost {}", rep["lost"])
    });
    let stderr = r.text("buf_error.stderr");
    f.check(c, stderr.contains("V4L2_BUF_FLAG_ERROR"), || {
        "no warning about the flagged buffer".into()
    });
    Ok(())
}

fn check_fatal(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("fatal")?;
    let c = "fatal";
    let err = rep["error"].as_str().unwrap_or_default();
    f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
    f.check(
        c,
        err.contains("fatal streaming error") && err.contains("VIDIOC_DQBUF"),
        || format!("error {err:?}"),
    );
    // The guest presses the control once the driver has handed out 5 buffers; the fifth may
    // still be in the capture loop when DQBUF starts failing, so 4 of them may be the frames
    // the report keeps.
    let seq = sequences(&rep);
    let received = num(&rep, "frames_received");
    f.check(c, received >= 4 && seq.len() as u64 == received, || {
        format!("{received} received, {} listed", seq.len())
    });
    Ok(())
}

fn check_disconnect(r: &Reports, f: &mut Failures) -> Result<(), String> {
    let rep = r.json("disconnect")?;
    let c = "disconnect";
    let err = rep["error"].as_str().unwrap_or_default();
    f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
    f.check(
        c,
        err.contains("disconnected") && err.contains("No such device"),
        || format!("error {err:?}"),
    );
    // The frames received before it stay in the report (at least 4: see check_fatal).
    let seq = sequences(&rep);
    let received = num(&rep, "frames_received");
    f.check(c, received >= 4 && seq.len() as u64 == received, || {
        format!("{received} received, {} listed", seq.len())
    });
    f.check(c, strictly_increasing(&seq), || format!("sequence {seq:?}"));
    f.check(c, rep["accepted"].is_object(), || {
        "accepted settings missing".into()
    });
    Ok(())
}

/// nokhwa's listing and cases (`--features nokhwa`): the same driver through nokhwa, which
/// has no trigger and passes on no driver sequence number (docs/nokhwa.md).
#[cfg(feature = "nokhwa")]
mod nokhwa_cases {
    use super::*;

    pub const CASES: [&str; 5] = [
        "nokhwa_grey",
        "nokhwa_freerun",
        "nokhwa_software",
        "nokhwa_drops",
        "nokhwa_disconnect",
    ];

    pub fn check(case: &str, r: &Reports, f: &mut Failures) -> Result<(), String> {
        match case {
            "nokhwa_grey" => grey(r, f),
            "nokhwa_freerun" => freerun(r, f),
            "nokhwa_software" => software(r, f),
            "nokhwa_drops" => drops(r, f),
            _ => disconnect(r, f),
        }
    }

    pub fn listing(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let list = r.json("cameras")?;
        let nk = list
            .as_array()
            .and_then(|a| a.iter().find(|b| b["backend"] == "nokhwa"))
            .ok_or("no nokhwa entry in the listing")?;
        f.check("cameras", nk["built"] == true, || format!("nokhwa: {nk}"));
        let devices = nk["devices"].as_array().cloned().unwrap_or_default();
        f.check(
            "cameras",
            devices.iter().any(|d| {
                d["id"] == "0"
                    && d["description"]
                        .as_str()
                        .unwrap_or("")
                        .contains("/dev/video0")
            }),
            || format!("nokhwa devices: {devices:?}"),
        );
        Ok(())
    }

    fn error_of(rep: &Value) -> String {
        rep["error"].as_str().unwrap_or("").to_string()
    }

    fn grey(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let c = "nokhwa_grey";
        f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
        let e = error_of(&r.json(c)?);
        f.check(
            c,
            e.contains("nokhwa cannot open camera 0") && e.contains("a format nokhwa knows"),
            || format!("error: {e}"),
        );
        Ok(())
    }

    fn freerun(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let c = "nokhwa_freerun";
        let rep = r.json(c)?;
        f.check(c, rep["error"].is_null(), || {
            format!("error: {}", rep["error"])
        });
        f.check(c, rep["trigger"]["matching"] == "timestamp-only", || {
            format!("trigger {}", rep["trigger"])
        });
        check_clean_stream(c, &rep, 10, f);
        for (name, want) in [
            ("pixel_format", "YUYV"),
            ("size", "320x180"),
            ("gain", "77"),
        ] {
            let got = accepted_of(&rep, name);
            f.check(c, got.as_deref() == Some(want), || {
                format!("{name}: {got:?}")
            });
        }
        f.check(c, accepted_of(&rep, "frame_counter").is_some(), || {
            "the frame counter's source is not recorded".into()
        });
        f.check(
            c,
            accepted_of(&rep, "conversion").is_some_and(|v| v.contains("YUYV → RGB"))
                && rep["info"]["channels"] == 3,
            || format!("conversion {:?}", accepted_of(&rep, "conversion")),
        );
        // No exposure control through nokhwa: the frame interval is reported as the exposure.
        f.check(c, rep["accepted"]["exposure_us"] == 100000.0, || {
            format!("exposure_us {}", rep["accepted"]["exposure_us"])
        });
        let ctl = r.text(&format!("{c}.v4l2ctl.txt"));
        f.check(c, ctl.contains("gain: 77"), || {
            format!("v4l2-ctl after: {ctl}")
        });
        Ok(())
    }

    fn software(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let c = "nokhwa_software";
        f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
        let e = error_of(&r.json(c)?);
        f.check(c, e.contains("nokhwa has no trigger"), || {
            format!("error: {e}")
        });
        Ok(())
    }

    fn drops(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let c = "nokhwa_drops";
        let rep = r.json(c)?;
        f.check(c, rep["error"].is_null(), || {
            format!("error: {}", rep["error"])
        });
        let seq = sequences(&rep);
        f.check(c, seq.len() == 20, || format!("{} frames", seq.len()));
        // The documented limit: nokhwa's count has no gaps, so nothing is counted lost ...
        f.check(c, seq.windows(2).all(|w| w[1] == w[0] + 1), || {
            format!("sequence {seq:?}")
        });
        f.check(c, num(&rep, "lost") == 0, || {
            format!("lost = {}", rep["lost"])
        });
        // ... while the stamps show the frames the driver dropped (gaps of 2+ intervals).
        let t = starts(&rep);
        let gaps = t.windows(2).filter(|w| w[1] - w[0] > 150_000_000).count();
        f.check(c, gaps > 0, || format!("no stamp gap at 50 % drops: {t:?}"));
        Ok(())
    }

    /// Unplugged mid-stream: nokhwa's blocking wait ends in an error that says so, and the
    /// frames before it stay in the report.
    fn disconnect(r: &Reports, f: &mut Failures) -> Result<(), String> {
        let c = "nokhwa_disconnect";
        f.check(c, r.rc(c) == Some(1), || format!("exit {:?}", r.rc(c)));
        let rep = r.json(c)?;
        let e = error_of(&rep);
        f.check(c, e.contains("disconnected"), || format!("error: {e}"));
        // At least 4: the fifth buffer may still be in the loop at the unplug (check_fatal).
        let kept = sequences(&rep).len() as u64;
        f.check(c, kept >= 4 && kept == num(&rep, "frames_received"), || {
            format!(
                "{kept} frames kept, frames_received {}",
                rep["frames_received"]
            )
        });
        Ok(())
    }
}

#[test]
fn vivid_guest_runs_the_cli_against_a_real_v4l2_driver() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("vivid-guest-run");
    // No earlier run's reports may stand in for this one's.
    if out.exists() {
        if let Err(e) = fs::remove_dir_all(&out) {
            panic!("cannot empty {}: {e}", out.display());
        }
    }
    let mut f = Failures::default();
    if let Err(e) = run_guest(&out) {
        f.0.push(e);
    }
    let r = Reports {
        dir: out.join("reports"),
    };
    let results = r.text("../results");
    let ran = results.lines().any(|l| l == "ALL DONE");
    if !ran {
        // Nothing to assert on: say why, loudly.
        panic!(
            "the vivid guest did not run its cases (this test needs QEMU, busybox-static, cpio, \
             kmod, v4l-utils and apt access; see docs/v4l2.md):\n{}",
            f.0.join("\n")
        );
    }
    for case in [
        "cameras",
        "negotiate",
        "odd_size",
        "freerun",
        "y16",
        "mjpeg",
        "drops",
        "streamon",
        "buf_error",
        "fatal",
        "disconnect",
    ] {
        let stderr = r.text(&format!("{case}.stderr"));
        f.check(case, !stderr.contains("panicked"), || {
            format!("panic:\n{stderr}")
        });
        let result = match case {
            "cameras" => check_cameras(&r, &mut f),
            "negotiate" => check_negotiate(&r, &mut f),
            "odd_size" => check_odd_size(&r, &mut f),
            "freerun" => check_freerun(&r, &mut f),
            "y16" => check_y16(&r, &mut f),
            "mjpeg" => check_mjpeg(&r, &mut f),
            "drops" => check_drops(&r, &mut f),
            "streamon" => check_streamon(&r, &mut f),
            "buf_error" => check_buf_error(&r, &mut f),
            "fatal" => check_fatal(&r, &mut f),
            _ => check_disconnect(&r, &mut f),
        };
        f.result(case, result);
    }
    #[cfg(feature = "nokhwa")]
    {
        let r_listing = nokhwa_cases::listing(&r, &mut f);
        f.result("cameras", r_listing);
        for case in nokhwa_cases::CASES {
            let stderr = r.text(&format!("{case}.stderr"));
            f.check(case, !stderr.contains("panicked"), || {
                format!("panic:\n{stderr}")
            });
            let result = nokhwa_cases::check(case, &r, &mut f);
            f.result(case, result);
        }
    }
    assert!(
        f.0.is_empty(),
        "{} check(s) failed (reports in {}):\n{}\n\nguest results:\n{results}",
        f.0.len(),
        r.dir.display(),
        f.0.join("\n")
    );
}
