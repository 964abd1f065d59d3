//! A small table for the unit tests of the table and of the transport fit.

use std::sync::OnceLock;

use super::{build, k_nodes, log_nodes, TableSettings, TransportTable};

/// A 2 × 2 table around τ1 = 1.5, τ2 = 0.75 (d = 0.5 mm: σ's1 ≈ 3, σ's2 ≈ 1.5 /mm), cheap
/// enough for a unit test: strong bottom absorption keeps the walks short.
pub(crate) fn small_settings() -> TableSettings {
    TableSettings {
        g: 0.9,
        eta: 1.4,
        tau1: vec![1.2, 1.8],
        tau2: vec![0.6, 0.9],
        b1: log_nodes(0.05, 0.4, 4),
        b2: log_nodes(0.02, 0.2, 4),
        k: k_nodes(1e-3, 1000.0, 44),
        photons_per_node: 6_000,
        seed: 3,
        batches: 16,
        max_steps_per_node: 2_000_000_000,
    }
}

pub(crate) fn small() -> &'static TransportTable {
    static T: OnceLock<TransportTable> = OnceLock::new();
    T.get_or_init(|| build(&small_settings(), &mut |_, _, _| {}).expect("small table"))
}
