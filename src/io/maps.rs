//! The per-pixel maps of [`crate::fit::maps`] on disk (`docs/formats.md`, "Per-pixel maps").
//!
//! One EXR, [`MAPS_EXR`], holds every channel's map set: float32 channels named
//! `<channel>.<plane>` (`R.r1`, `R.albedo2`, `G.sigma_a2_per_mm`, …, see
//! [`crate::fit::maps::Plane::name`]) and `<channel>.status`, the [`PixelStatus`] code as an
//! exact small integer in float32 (0 = valid). Invalid pixels hold 0 in every plane.
//! [`MAPS_STATUS_JSON`] holds the status names and codes and, per channel, the count of each.
//! Both are written atomically (the EXR first). The project's own [`super::read_exr_layers`]
//! does not read this file back (its layers are not images); EXR viewers and the `exr` crate do.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::{atomic::write_json, exr_file::write_exr_planes, ExrCompression, IoLayerError};
use crate::fit::maps::{MapSet, PixelStatus, Plane};

/// File name of the maps EXR inside the output folder.
pub const MAPS_EXR: &str = "maps.exr";
/// File name of the per-status pixel counts inside the output folder.
pub const MAPS_STATUS_JSON: &str = "maps_status.json";

#[derive(Serialize)]
struct StatusFile<'a> {
    /// Code (as stored in `<channel>.status`) → status name.
    codes: BTreeMap<u8, &'static str>,
    width: usize,
    height: usize,
    /// Channel → status name → pixel count.
    counts: BTreeMap<&'a str, BTreeMap<&'static str, u64>>,
}

/// One plane of a maps file, `<channel>.<plane>` (e.g. `R.r1`, `G.status`), in row order: for
/// scripts and tests that read the maps back.
pub fn read_map_plane(path: &Path, name: &str) -> Result<Vec<f32>, IoLayerError> {
    use exr::prelude::*;
    if !path.is_file() {
        return Err(IoLayerError::NotFound {
            path: path.to_path_buf(),
        });
    }
    let image = read_all_flat_layers_from_file(path)
        .map_err(|e| IoLayerError::decode(path, "OpenEXR", e.to_string()))?;
    let ch = image
        .layer_data
        .first()
        .and_then(|l| {
            l.channel_data
                .list
                .iter()
                .find(|c| c.name.to_string() == name)
        })
        .ok_or_else(|| IoLayerError::invalid(path, format!("no channel {name:?}")))?;
    match &ch.sample_data {
        FlatSamples::F32(v) => Ok(v.clone()),
        _ => Err(IoLayerError::invalid(
            path,
            format!("channel {name:?} is not 32-bit float"),
        )),
    }
}

/// Writes `sets` (channel name, e.g. `R`, and its maps; all the same size) as
/// `dir/`[`MAPS_EXR`] and `dir/`[`MAPS_STATUS_JSON`].
pub fn write_map_sets(
    dir: &Path,
    sets: &[(&str, &MapSet)],
    compression: ExrCompression,
) -> Result<(), IoLayerError> {
    let exr = dir.join(MAPS_EXR);
    let Some((_, first)) = sets.first() else {
        return Err(IoLayerError::invalid(&exr, "no map sets to write"));
    };
    let (width, height) = (first.width(), first.height());
    let mut planes = Vec::new();
    for (name, set) in sets {
        if name.is_empty() || name.contains('.') {
            return Err(IoLayerError::invalid(
                &exr,
                format!("channel name {name:?} is empty or contains '.'"),
            ));
        }
        if (set.width(), set.height()) != (width, height) {
            return Err(IoLayerError::invalid(
                &exr,
                format!(
                    "map set {name:?} is {}x{}, the first is {width}x{height}",
                    set.width(),
                    set.height()
                ),
            ));
        }
        for plane in Plane::ALL {
            planes.push((
                format!("{name}.{}", plane.name()),
                set.plane(plane).to_vec(),
            ));
        }
        planes.push((
            format!("{name}.status"),
            set.status().iter().map(|&c| f32::from(c)).collect(),
        ));
    }
    write_exr_planes(&exr, width, height, planes, compression)?;
    let file = StatusFile {
        codes: PixelStatus::ALL
            .iter()
            .map(|&s| (s as u8, s.name()))
            .collect(),
        width,
        height,
        counts: sets
            .iter()
            .map(|(name, set)| {
                let c = set
                    .counts()
                    .into_iter()
                    .map(|(s, n)| (s.name(), n))
                    .collect();
                (*name, c)
            })
            .collect(),
    };
    write_json(&dir.join(MAPS_STATUS_JSON), &file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::maps::{
        compute_maps, Interface, MapInput, MapTables, RegionIds, RegionParams,
        DEFAULT_TABLE_TOLERANCE,
    };
    use crate::model::Boundary;

    #[test]
    fn maps_round_trip_through_exr_and_json() {
        let p = RegionParams {
            sigma_t_prime1_per_mm: 3.0,
            thickness_mm: 0.1,
            sigma_t_prime2_per_mm: 1.5,
            eta: 1.4,
            interface: Interface::IndexMatched { eta2: 1.4 },
            boundary: Boundary::PartialCurrent,
        };
        let tables = MapTables::new(&[p], DEFAULT_TABLE_TOLERANCE).unwrap();
        let rd = [0.2f32, 0.2, f32::NAN, 0.15, 0.2, 0.9];
        let ri = [0.3f32, 0.2, 0.2, 0.2, 0.99, 0.3];
        let input = MapInput {
            width: 3,
            height: 2,
            r_direct: &rd,
            r_indirect: &ri,
            skip: None,
            regions: RegionIds::Single,
        };
        let maps = compute_maps(&input, &tables).unwrap();
        let dir = tempfile::tempdir().unwrap();
        write_map_sets(dir.path(), &[("R", &maps)], ExrCompression::Zip).unwrap();
        let find = |name: &str| exr_plane(&dir.path().join(MAPS_EXR), name).unwrap_or_default();
        assert_eq!(find("R.albedo2"), maps.plane(Plane::Albedo2));
        let status: Vec<u8> = find("R.status").iter().map(|&v| v as u8).collect();
        assert_eq!(status, maps.status());
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(MAPS_STATUS_JSON)).unwrap(),
        )
        .unwrap();
        assert_eq!(json["counts"]["R"]["valid"], maps.count(PixelStatus::Valid));
        assert_eq!(json["counts"]["R"]["non_finite"], 1);
        assert_eq!(json["codes"]["7"], "km_invalid");
        let other = compute_maps(
            &MapInput {
                width: 2,
                height: 3,
                ..input
            },
            &tables,
        )
        .unwrap();
        assert!(write_map_sets(
            dir.path(),
            &[("R", &maps), ("G", &other)],
            ExrCompression::None
        )
        .is_err());
        assert!(write_map_sets(dir.path(), &[("R.x", &maps)], ExrCompression::None).is_err());
    }

    fn exr_plane(path: &Path, name: &str) -> Option<Vec<f32>> {
        read_map_plane(path, name).ok()
    }
}
