//! The simulated projector: records what is shown, and when it becomes visible, on the shared
//! [`SimWorld`] timeline that the simulated camera reads.

use super::{check_rasters, PatternRaster, Presented, Projector, ProjectorInfo};
use crate::rig::camera::sim::SimWorld;
use crate::rig::DeviceError;

/// A projector that lives in simulated time.
pub struct SimProjector {
    world: SimWorld,
}

impl SimProjector {
    pub fn new(world: SimWorld) -> Self {
        Self { world }
    }
}

impl Projector for SimProjector {
    fn info(&self) -> ProjectorInfo {
        self.world.projector_info()
    }

    fn upload(&mut self, patterns: &[PatternRaster]) -> Result<(), DeviceError> {
        check_rasters(&self.info(), patterns)?;
        self.world.set_patterns(patterns.to_vec());
        Ok(())
    }

    fn show(&mut self, index: usize) -> Result<Presented, DeviceError> {
        let count = self.world.pattern_count();
        if index >= count {
            return Err(DeviceError::NoSuchPattern {
                device: self.info().name,
                index,
                count,
            });
        }
        let clock = self.world.clock();
        let submitted_ns = clock.now_ns();
        // Presentation happens at the next refresh boundary, like a vsync'd swap.
        let period_ns = self.world.refresh_period_ns();
        let presented_ns = submitted_ns.div_ceil(period_ns).saturating_mul(period_ns);
        clock.sleep_until_ns(presented_ns);
        self.world.record_shown(index, presented_ns);
        Ok(Presented {
            index,
            submitted_ns,
            presented_ns,
        })
    }
}
