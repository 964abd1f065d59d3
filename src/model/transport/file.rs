//! The table's file format: a magic line, a format version, a JSON header (the build settings and
//! quality), then R̂1 and Î as little-endian f32 (docs/formats.md, "Transport tables").

use serde::{Deserialize, Serialize};

use super::{TableQuality, TableSettings, TransportError, TransportTable};

/// First bytes of a table file.
pub const MAGIC: &[u8; 18] = b"skinrig-transport\n";
/// The format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Largest JSON header accepted.
const MAX_HEADER_BYTES: u64 = 1 << 20;

#[derive(Serialize, Deserialize)]
struct Header {
    settings: TableSettings,
    quality: TableQuality,
}

impl TransportTable {
    /// The table as file bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            settings: self.settings.clone(),
            quality: self.quality.clone(),
        };
        // A struct of numbers and vectors always serialises.
        let json = serde_json::to_vec_pretty(&header).unwrap_or_default();
        let mut out = Vec::with_capacity(
            MAGIC.len() + 12 + json.len() + 4 * (self.direct.len() + self.indirect.len()),
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(&json);
        for v in self.direct.iter().chain(&self.indirect) {
            out.extend_from_slice(&(*v as f32).to_le_bytes());
        }
        out
    }

    /// A table from file bytes, every size checked before it is used.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, TransportError> {
        let bad = |what: String| TransportError::Format(what);
        let rest = bytes
            .strip_prefix(MAGIC.as_slice())
            .ok_or_else(|| bad("not a skinrig transport table (no magic line)".into()))?;
        if rest.len() < 12 {
            return Err(bad("truncated before the header".into()));
        }
        let version = u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]);
        if version != FORMAT_VERSION {
            return Err(bad(format!(
                "format version {version}; this build reads {FORMAT_VERSION}"
            )));
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&rest[4..12]);
        let header_len = u64::from_le_bytes(len8);
        if header_len > MAX_HEADER_BYTES || header_len > (rest.len() - 12) as u64 {
            return Err(bad(format!(
                "header of {header_len} bytes (at most {MAX_HEADER_BYTES}, and within the file)"
            )));
        }
        let header_end = 12 + header_len as usize;
        let header: Header = serde_json::from_slice(&rest[12..header_end])
            .map_err(|e| bad(format!("header: {e}")))?;
        header.settings.validate()?;
        let s = &header.settings;
        let nd = s.tau1.len() * s.b1.len() * s.k.len();
        let ni = s.indirect_values();
        let data = &rest[header_end..];
        if data.len() != 4 * (nd + ni) {
            return Err(bad(format!(
                "{} bytes of values; the header's grid needs {}",
                data.len(),
                4 * (nd + ni)
            )));
        }
        let values: Vec<f64> = data
            .chunks_exact(4)
            .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
            .collect();
        let (direct, indirect) = values.split_at(nd);
        TransportTable::from_parts(
            header.settings,
            header.quality,
            direct.to_vec(),
            indirect.to_vec(),
        )
    }
}
