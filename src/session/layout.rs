//! The session folder's names: every file and folder a session writes, in one place, so the
//! steps that write them, resume (which walks them) and the readers agree.
//!
//! ```text
//! manifest.json          the resolved config, devices, plan, every frame, status
//! journal.jsonl          one line per frame, appended after its file is in place
//! frames/NNN-<name>.png  every captured frame (16-bit PNG, or float EXR), in capture order
//! direct.exr global.exr  the separation; qa.exr its QA layers; separation.json its summary
//! previews/{direct,global}.png
//! r_direct.exr r_indirect.exr profile.csv lsf-<C>.csv   the measurement (albedo, profile)
//! fit.json fit-<C>.svg maps.exr                          the fit
//! truth/{direct,global,background}.exr                   simulated rig only
//! previous/<n>/          results `fit --session` replaced in place (manifest `superseded`)
//! ```

/// The manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The frame journal.
pub const JOURNAL_FILE: &str = "journal.jsonl";
/// Captured frames.
pub const FRAMES_DIR: &str = "frames";
/// The separation's direct image.
pub const DIRECT_FILE: &str = "direct.exr";
/// The separation's global image.
pub const GLOBAL_FILE: &str = "global.exr";
/// The separation's QA layers.
pub const QA_FILE: &str = "qa.exr";
/// The separation's summary.
pub const SEPARATION_JSON: &str = "separation.json";
/// Tone-mapped previews of the separation.
pub const PREVIEWS_DIR: &str = "previews";
/// Calibrated reflectance images, written beside `direct.exr` / `global.exr`.
pub const R_DIRECT_FILE: &str = "r_direct.exr";
/// The calibrated global (indirect) image.
pub const R_INDIRECT_FILE: &str = "r_indirect.exr";
/// The primary channel's line profile.
pub const PROFILE_FILE: &str = "profile.csv";
/// The line spread function of channel `C` is `lsf-<C>.csv` (see [`region_file`]).
pub const LSF_PREFIX: &str = "lsf";
/// The fit's parameters.
pub const FIT_FILE: &str = "fit.json";
/// Where results replaced in place are kept: `previous/<n>/`, n = 1, 2, …
pub const PREVIOUS_DIR: &str = "previous";
/// The simulator's ground truth.
pub const TRUTH_DIR: &str = "truth";
/// The ground truth's files, relative to the session folder.
pub const TRUTH_FILES: [&str; 3] = [
    "truth/direct.exr",
    "truth/global.exr",
    "truth/background.exr",
];
/// On two-layer skin, where `truth/direct.exr` and `global.exr` are the separation's split:
/// the top layer's whole light (R1) and the light that crossed it (the indirect).
pub const TRUTH_LAYER_FILES: [&str; 2] = ["truth/layer1.exr", "truth/indirect.exr"];
/// The folders a session writes files into (resume looks in each for stray temp files).
pub const FOLDERS: [&str; 4] = [".", FRAMES_DIR, PREVIEWS_DIR, TRUTH_DIR];

/// A separation preview, relative to the session folder: `previews/<name>.png`.
pub fn preview_file(name: &str) -> String {
    format!("{PREVIEWS_DIR}/{name}.png")
}

/// Whether `name`, a file in the session folder, is the fit's: `fit.json`, a plot
/// `fit-….svg`, or the per-pixel maps.
pub fn is_fit_output(name: &str) -> bool {
    name == FIT_FILE
        || name == crate::io::MAPS_EXR
        || name == crate::io::MAPS_STATUS_JSON
        || (name.starts_with("fit-") && name.ends_with(".svg"))
}

/// Capture `order`'s frame file without its extension: `frames/NNN-<name>`.
pub fn frame_stem(order: usize, name: &str) -> String {
    format!("{FRAMES_DIR}/{order:03}-{name}")
}

/// The file of a region's per-channel output: `<prefix>-<C>.<ext>` in a one-region session,
/// `<prefix>-<region>-<C>.<ext>` with several.
pub fn region_file(prefix: &str, region: &str, several: bool, channel: &str, ext: &str) -> String {
    if several {
        format!("{prefix}-{region}-{channel}.{ext}")
    } else {
        format!("{prefix}-{channel}.{ext}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_stay_inside_the_folder_they_name() {
        assert_eq!(frame_stem(7, "white"), "frames/007-white");
        assert_eq!(preview_file("direct"), "previews/direct.png");
        assert_eq!(region_file("lsf", "cheek", false, "R", "csv"), "lsf-R.csv");
        assert_eq!(
            region_file("fit", "cheek", true, "G", "svg"),
            "fit-cheek-G.svg"
        );
        assert!(is_fit_output("fit.json") && is_fit_output("fit-cheek-G.svg"));
        assert!(is_fit_output("maps.exr") && is_fit_output("maps_status.json"));
        assert!(!is_fit_output("fit.svg.tmp") && !is_fit_output("profile.csv"));
        for t in TRUTH_FILES {
            assert!(t.starts_with(TRUTH_DIR));
        }
    }
}
