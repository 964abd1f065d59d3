//! Writing a separation result: the same files whether it came from a live session or from
//! `skinrig separate`, so that one can be checked against the other.

use std::path::Path;

use serde::Serialize;

use super::layout::{
    preview_file, DIRECT_FILE, GLOBAL_FILE, PREVIEWS_DIR, QA_FILE, SEPARATION_JSON,
};
use crate::image::Image;
use crate::io::{self, ExrCompression, PreviewSettings};
use crate::separate::Separation;

/// What `separation.json` holds.
#[derive(Debug, Serialize)]
struct SeparationJson<'a> {
    software: super::manifest::SoftwareInfo,
    estimator: String,
    black_level: f64,
    black_level_source: String,
    stats: &'a crate::separate::SeparationStats,
    files: &'a [String],
}

/// Writes direct/global EXR, the QA maps, `separation.json` and (optionally) previews into `dir`.
/// Returns the files written, relative to `dir`.
pub fn write_separation(
    dir: &Path,
    sep: &Separation,
    compression: ExrCompression,
    previews: bool,
) -> Result<Vec<String>, io::IoLayerError> {
    let mut files = vec![DIRECT_FILE.to_string(), GLOBAL_FILE.to_string()];
    io::write_exr(&dir.join(DIRECT_FILE), &sep.direct, compression)?;
    io::write_exr(&dir.join(GLOBAL_FILE), &sep.global, compression)?;

    let saturation = sep.qa.saturation.to_image();
    let background = sep.qa.background.to_image();
    let mut layers: Vec<(&str, &Image)> = vec![
        ("l_plus", &sep.qa.l_plus),
        ("l_minus", &sep.qa.l_minus),
        ("saturation", &saturation),
        ("background", &background),
    ];
    if let Some(c) = &sep.qa.closure {
        layers.push(("closure", c));
    }
    io::write_exr_layers(&dir.join(QA_FILE), &layers, compression)?;
    files.push(QA_FILE.to_string());

    if previews {
        let pdir = dir.join(PREVIEWS_DIR);
        std::fs::create_dir_all(&pdir).map_err(|source| io::IoLayerError::Io {
            path: pdir.clone(),
            action: "create directory",
            source,
        })?;
        for (name, im) in [("direct", &sep.direct), ("global", &sep.global)] {
            let rel = preview_file(name);
            io::write_preview_png16(&dir.join(&rel), im, &PreviewSettings::default())?;
            files.push(rel);
        }
    }
    files.push(SEPARATION_JSON.to_string());
    let json = SeparationJson {
        software: super::manifest::SoftwareInfo::current(),
        estimator: sep.estimator.to_string(),
        black_level: sep.black_level,
        black_level_source: format!("{:?}", sep.black_level_source),
        stats: &sep.stats,
        files: &files,
    };
    io::write_json(&dir.join(SEPARATION_JSON), &json)?;
    Ok(files)
}
