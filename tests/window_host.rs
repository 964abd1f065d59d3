//! The window host as the daemon will use it: one event loop for the process, sessions on
//! another thread, and the window staying up between sessions. One test in this file: winit
//! builds one event loop per process.

use std::sync::Arc;

use skinrig::rig::camera::screen::{ScreenCamera, ScreenRect};
use skinrig::rig::projector::window::{run_host, WindowSettings};
use skinrig::rig::xserver::{start_or_skip, XServer};
use skinrig::rig::{Camera, Clock, PatternRaster, Projector, SystemClock};

fn raster(name: &str, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> PatternRaster {
    PatternRaster {
        name: name.into(),
        width: w,
        height: h,
        data: (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect(),
    }
}

fn grab_equals(clock: &Arc<dyn Clock>, want: &PatternRaster) -> usize {
    let rect = ScreenRect {
        x: 0,
        y: 0,
        width: want.width,
        height: want.height,
    };
    let mut cam = ScreenCamera::open(None, rect, 1, clock.clone()).unwrap();
    cam.software_trigger().unwrap();
    let f = cam.receive(1_000_000_000).unwrap();
    f.image
        .data()
        .iter()
        .zip(&want.data)
        .filter(|(g, w)| **g != f32::from(**w))
        .count()
}

#[test]
fn the_window_stays_up_between_sessions_and_takes_new_patterns() {
    let Some(x) = start_or_skip(XServer::xvfb(320, 240)).unwrap() else {
        return;
    };
    let rt = tempfile::tempdir().unwrap();
    // The process's only display: set before winit connects (no other thread reads it yet).
    std::env::set_var("DISPLAY", x.display());
    std::env::set_var("XDG_RUNTIME_DIR", rt.path());
    std::env::remove_var("XAUTHORITY");
    let icd = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json";
    if std::path::Path::new(icd).exists() {
        std::env::set_var("VK_ICD_FILENAMES", icd);
    }
    let result = run_host(|host| {
        let settings = WindowSettings {
            pace_hz: 240.0,
            ..WindowSettings::default()
        };
        let ramp = raster("ramp", 320, 240, |x, y| ((x + 3 * y) % 256) as u8);
        let bars = raster(
            "bars",
            320,
            240,
            |x, _| if (x / 7) % 2 == 0 { 200 } else { 3 },
        );
        let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());

        // Session 1.
        let mut first = host.open_projector(&settings, clock.clone(), None).unwrap();
        assert!(!first.reused());
        assert_eq!(first.info().origin_px, Some([0, 0]));
        first.upload(std::slice::from_ref(&ramp)).unwrap();
        let p = first.show(0).unwrap();
        assert!(p.presented_ns >= p.submitted_ns);
        std::thread::sleep(std::time::Duration::from_millis(30));
        assert_eq!(grab_equals(&clock, &ramp), 0, "session 1 shows its pattern");
        let id = first.window_id();
        drop(first);

        // Between sessions the window is still up, still showing session 1's last pattern.
        std::thread::sleep(std::time::Duration::from_millis(30));
        assert_eq!(grab_equals(&clock, &ramp), 0, "the window stayed up");

        // Session 2 takes it over, with another clock and other patterns.
        let clock2: Arc<dyn Clock> = Arc::new(SystemClock::new());
        let mut second = host
            .open_projector(&settings, clock2.clone(), None)
            .unwrap();
        assert!(second.reused());
        assert_eq!(second.window_id(), id);
        second.upload(&[bars.clone(), ramp.clone()]).unwrap();
        second.show(0).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(30));
        assert_eq!(
            grab_equals(&clock2, &bars),
            0,
            "session 2 shows its own pattern"
        );
        let err = second.show(2).unwrap_err().to_string();
        assert!(
            err.contains("pattern index 2 is out of range (2 patterns"),
            "{err}"
        );
        let stats = second.stats().unwrap();
        assert_eq!(
            stats.texture_uploads, 3,
            "one upload per pattern, none per show"
        );

        // A closed window is gone; a new open makes a new one.
        second.close().unwrap();
        let third = host.open_projector(&settings, clock2, None).unwrap();
        assert!(!third.reused());
        assert_ne!(third.window_id(), id);
        7
    });
    assert_eq!(result.unwrap(), 7);
}
