//! Time sources for the capture loop.
//!
//! The loop never calls `std::thread::sleep` directly: it asks a [`Clock`]. Hardware uses
//! [`SystemClock`]; the simulated rig uses [`VirtualClock`], whose `sleep` advances time
//! instantly, so that simulated latencies of hundreds of milliseconds cost nothing in tests and
//! every run is deterministic.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A host timestamp as a driver or library reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostTime {
    /// Nanoseconds of `CLOCK_MONOTONIC` (V4L2 buffer stamps with the monotonic flag).
    Monotonic(u64),
    /// Nanoseconds of `CLOCK_REALTIME` since the Unix epoch (Aravis' system timestamp).
    Realtime(u64),
}

/// Monotonic nanoseconds since the clock's origin, and a way to wait.
pub trait Clock: Send + Sync {
    fn now_ns(&self) -> u64;
    /// `t` on this clock, where this clock runs on the host's time (`None` for a virtual
    /// clock, or for a stamp before this clock's origin).
    // A conversion from the host's clocks onto this one: it needs this clock's origin.
    #[allow(clippy::wrong_self_convention)]
    fn from_host_ns(&self, t: HostTime) -> Option<u64> {
        let _ = t;
        None
    }
    /// Waits `ns` nanoseconds (real or virtual).
    fn sleep_ns(&self, ns: u64);
    /// Waits until `deadline_ns`; returns at once if it has passed.
    fn sleep_until_ns(&self, deadline_ns: u64) {
        let now = self.now_ns();
        if deadline_ns > now {
            self.sleep_ns(deadline_ns - now);
        }
    }
}

/// Wall-clock time from a monotonic origin taken at construction.
#[derive(Debug)]
pub struct SystemClock {
    origin: Instant,
    /// The origin on `CLOCK_MONOTONIC` and `CLOCK_REALTIME`, ns, read together with `origin`
    /// (`Instant` is `CLOCK_MONOTONIC` on Linux), so device stamps map onto this clock.
    origin_monotonic_ns: Option<u64>,
    origin_realtime_ns: Option<u64>,
}

fn read_clock_ns(id: libc::clockid_t) -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(id, &mut ts) };
    if rc != 0 {
        return None;
    }
    let s = u64::try_from(ts.tv_sec).ok()?;
    let ns = u64::try_from(ts.tv_nsec).ok()?;
    s.checked_mul(1_000_000_000)?.checked_add(ns)
}

impl SystemClock {
    pub fn new() -> Self {
        let origin_realtime_ns = read_clock_ns(libc::CLOCK_REALTIME);
        let origin_monotonic_ns = read_clock_ns(libc::CLOCK_MONOTONIC);
        Self {
            origin: Instant::now(),
            origin_monotonic_ns,
            origin_realtime_ns,
        }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now_ns(&self) -> u64 {
        u64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
    fn sleep_ns(&self, ns: u64) {
        std::thread::sleep(Duration::from_nanos(ns));
    }
    #[allow(clippy::wrong_self_convention)]
    fn from_host_ns(&self, t: HostTime) -> Option<u64> {
        match t {
            HostTime::Monotonic(ns) => ns.checked_sub(self.origin_monotonic_ns?),
            HostTime::Realtime(ns) => ns.checked_sub(self.origin_realtime_ns?),
        }
    }
}

/// Simulated time: starts at 0 and moves only when someone sleeps or advances it.
#[derive(Debug, Default)]
pub struct VirtualClock {
    now_ns: AtomicU64,
}

impl VirtualClock {
    pub fn new() -> Self {
        Self::default()
    }
    /// Moves time forward to `t_ns` if it is later than now (time never goes back).
    pub fn advance_to(&self, t_ns: u64) {
        self.now_ns.fetch_max(t_ns, Ordering::SeqCst);
    }
}

impl Clock for VirtualClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::SeqCst)
    }
    fn sleep_ns(&self, ns: u64) {
        self.now_ns.fetch_add(ns, Ordering::SeqCst);
    }
}

/// Converts milliseconds (config units) to whole nanoseconds, saturating; negative → 0.
pub fn ms_to_ns(ms: f64) -> u64 {
    if ms.is_finite() && ms > 0.0 {
        let ns = ms * 1e6;
        if ns >= u64::MAX as f64 {
            u64::MAX
        } else {
            ns.round() as u64
        }
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_stamps_land_on_the_system_clock() {
        let c = SystemClock::new();
        std::thread::sleep(Duration::from_millis(2));
        for id in [libc::CLOCK_MONOTONIC, libc::CLOCK_REALTIME] {
            let host = read_clock_ns(id).unwrap();
            let now = c.now_ns();
            let t = if id == libc::CLOCK_MONOTONIC {
                HostTime::Monotonic(host)
            } else {
                HostTime::Realtime(host)
            };
            let mapped = c.from_host_ns(t).unwrap();
            // Read within microseconds of each other; the realtime clock may be slewed a little.
            assert!(mapped.abs_diff(now) < 1_000_000, "{mapped} vs {now}");
            assert!(mapped >= 2_000_000);
        }
        // Before the origin there is nothing on this clock; a virtual clock has no host time.
        assert_eq!(c.from_host_ns(HostTime::Monotonic(0)), None);
        assert_eq!(
            VirtualClock::new().from_host_ns(HostTime::Monotonic(5)),
            None
        );
    }

    #[test]
    fn virtual_clock_moves_only_forward() {
        let c = VirtualClock::new();
        assert_eq!(c.now_ns(), 0);
        c.sleep_ns(5);
        c.advance_to(3);
        assert_eq!(c.now_ns(), 5);
        c.sleep_until_ns(20);
        assert_eq!(c.now_ns(), 20);
        c.sleep_until_ns(10);
        assert_eq!(c.now_ns(), 20);
    }

    #[test]
    fn ms_conversion_saturates_and_clamps() {
        assert_eq!(ms_to_ns(1.5), 1_500_000);
        assert_eq!(ms_to_ns(-2.0), 0);
        assert_eq!(ms_to_ns(f64::NAN), 0);
        assert_eq!(ms_to_ns(1e300), u64::MAX);
    }
}
