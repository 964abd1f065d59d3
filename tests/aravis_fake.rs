//! The Aravis backend against Aravis' own GigE Vision simulator, `arv-fake-gv-camera-0.8 -i
//! 127.0.0.1`, run by each test as a separate process: discovery, GVCP register access and
//! the GVSP stream all go through the loopback network stack, as with a real camera.
//!
//! Environment: Debian `aravis-tools` provides the simulator (`scripts/test` installs it);
//! `SKINRIG_ARV_FAKE_GV_CAMERA` names another binary. A missing binary, a simulator that does
//! not answer, or another GigE Vision device already answering on 127.0.0.1:3956 fails the
//! test with the reason: two simulators both bind UDP 3956 and answer each other's discovery,
//! so tests run one simulator at a time (a lock in this process and a file lock across
//! processes) and kill it when done (a Drop guard).
//!
//! What the simulator is (Aravis 0.8.26): a 512x512 camera with `ExposureTimeAbs` (10 µs –
//! 10 s, whole µs), `GainRaw` (0–10), pixel formats Mono8, Mono16, RGB8 and Bayer 8-bit,
//! `TriggerSource` Line0 or Software; its frame ids start at 65401 and wrap after 65535; it
//! sends a Mono8 diagonal ramp `(x + y + frame_id) mod 255` (times `1 + gain +
//! log10(exposure_us / 10000)`, i.e. exactly the ramp at 10 ms and gain 0), which lets every
//! delivered frame be checked against its frame id. `-r N` drops N of every 1000 GVSP
//! packets; it answers no packet resend requests (Aravis sets resends to Never for it), so
//! a frame that loses a packet is lost.
#![cfg(feature = "aravis")]

use std::collections::BTreeMap;
use std::fs::File;
use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use skinrig::rig::camera::aravis::{self as arv, AravisCamera};
use skinrig::rig::trigger::SoftwareTrigger;
use skinrig::rig::{
    capture_pattern, Camera, CameraBackend, CameraConfig, CameraSettings, CaptureSettings, Clock,
    DeviceError, Frame, PatternRaster, Presented, Projector, ProjectorInfo, Rig, SystemClock,
    TriggerMode,
};

const FAKE_ID: &str = "Aravis-Fake-GV01";
const FAKE_ADDRESS: &str = "127.0.0.1";
const FAKE_WIDTH: usize = 512;
const FAKE_HEIGHT: usize = 512;

// -------------------------------------------------------------------------------------------
// The simulator process
// -------------------------------------------------------------------------------------------

/// The simulator's binary: `$SKINRIG_ARV_FAKE_GV_CAMERA`, or the first of the Debian names on
/// `PATH`.
fn fake_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("SKINRIG_ARV_FAKE_GV_CAMERA") {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "SKINRIG_ARV_FAKE_GV_CAMERA={} is not a file",
            p.display()
        );
        return p;
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in ["arv-fake-gv-camera-0.8", "arv-fake-gv-camera"] {
        for dir in std::env::split_paths(&path) {
            let candidate = dir.join(name);
            if candidate.is_file() {
                return candidate;
            }
        }
    }
    panic!(
        "Aravis' GigE Vision simulator (arv-fake-gv-camera-0.8) is not on PATH: install the \
         Debian package aravis-tools (scripts/test does), or set SKINRIG_ARV_FAKE_GV_CAMERA"
    );
}

/// One simulator at a time: in this process, and across processes (another test binary, another
/// checkout) by a file lock.
struct SimulatorLock {
    _in_process: MutexGuard<'static, ()>,
    _file: File,
}

fn simulator_lock() -> SimulatorLock {
    static IN_PROCESS: Mutex<()> = Mutex::new(());
    // A test that failed while holding it left nothing behind (its guard killed its
    // simulator), so a poisoned lock is taken as is.
    let guard = IN_PROCESS.lock().unwrap_or_else(|p| p.into_inner());
    let path = std::env::temp_dir().join("skinrig-arv-fake-gv-camera.lock");
    let file = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .unwrap_or_else(|e| panic!("cannot open the simulator lock {}: {e}", path.display()));
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        // SAFETY: flock on a file descriptor this function owns; no memory is involved.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc == 0 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "another process has held {} for 2 minutes (another simulator test running?)",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    SimulatorLock {
        _in_process: guard,
        _file: file,
    }
}

/// Whether a GigE Vision device answers a GVCP discovery command on 127.0.0.1:3956.
fn gvcp_answers(wait: Duration) -> bool {
    let Ok(socket) = UdpSocket::bind((FAKE_ADDRESS, 0)) else {
        return false;
    };
    if socket.set_read_timeout(Some(wait)).is_err() {
        return false;
    }
    // GVCP header: key 0x42, flags 0x11 (ack required, broadcast ack allowed), command
    // DISCOVERY_CMD 0x0002, payload length 0, request id 1.
    let discovery = [0x42, 0x11, 0x00, 0x02, 0x00, 0x00, 0x00, 0x01];
    if socket.send_to(&discovery, (FAKE_ADDRESS, 3956)).is_err() {
        return false;
    }
    let mut reply = [0u8; 512];
    // DISCOVERY_ACK is 0x0003 in bytes 2..4.
    matches!(socket.recv_from(&mut reply), Ok((n, _)) if n >= 8 && reply[2..4] == [0x00, 0x03])
}

/// A running simulator; killed when dropped.
struct Simulator {
    child: Child,
    log: tempfile::NamedTempFile,
    _lock: SimulatorLock,
}

impl Simulator {
    /// Starts `arv-fake-gv-camera-0.8 -i 127.0.0.1 [-r lost_per_thousand]` and waits until it
    /// answers discovery.
    fn start(lost_per_thousand: Option<u32>) -> Self {
        let lock = simulator_lock();
        let binary = fake_binary();
        assert!(
            !gvcp_answers(Duration::from_millis(300)),
            "a GigE Vision device already answers on {FAKE_ADDRESS}:3956 before this test \
             started its simulator (a stray arv-fake-gv-camera?): stop it, the two would answer \
             each other's discovery"
        );
        let log = tempfile::NamedTempFile::new().expect("a temporary file for the simulator's log");
        let mut cmd = Command::new(&binary);
        cmd.args(["-i", FAKE_ADDRESS]);
        if let Some(r) = lost_per_thousand {
            cmd.args(["-r", &r.to_string()]);
        }
        let out = log.reopen().expect("the log file reopens");
        let err = log.reopen().expect("the log file reopens");
        let child = cmd
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", binary.display()));
        let mut sim = Self {
            child,
            log,
            _lock: lock,
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Ok(Some(status)) = sim.child.try_wait() {
                panic!(
                    "{} exited ({status}) before answering: {}",
                    binary.display(),
                    sim.log_text()
                );
            }
            if gvcp_answers(Duration::from_millis(200)) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "{} did not answer GVCP discovery on {FAKE_ADDRESS}:3956 within 10 s: {}",
                binary.display(),
                sim.log_text()
            );
        }
        sim
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(self.log.path()).unwrap_or_default()
    }

    /// Kills the simulator now (a camera that goes away mid-stream).
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Simulator {
    fn drop(&mut self) {
        self.kill();
    }
}

// -------------------------------------------------------------------------------------------
// Helpers
// -------------------------------------------------------------------------------------------

fn config() -> CameraConfig {
    CameraConfig {
        kind: CameraBackend::Aravis,
        device: Some(FAKE_ADDRESS.into()),
        ..CameraConfig::default()
    }
}

fn open(config: &CameraConfig) -> (AravisCamera, Arc<dyn Clock>) {
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let cam = AravisCamera::open(config, clock.clone())
        .unwrap_or_else(|e| panic!("the simulator's camera opens: {e}"));
    (cam, clock)
}

/// Exposure and gain at which the simulator sends exactly the ramp.
const RAMP_SETTINGS: CameraSettings = CameraSettings {
    exposure_us: 10_000.0,
    gain_db: 0.0,
};

/// The camera's raw frame id of an unwrapped sequence number (the unwrapper starts at the
/// camera's own id).
fn raw_id(sequence: u64) -> u64 {
    (sequence - 1) % 65_535 + 1
}

/// Checks a Mono8 frame against the simulator's ramp for its frame id.
fn assert_is_the_ramp(frame: &Frame) {
    let id = raw_id(frame.sequence);
    let img = &frame.image;
    assert_eq!(
        (img.width(), img.height(), img.channels()),
        (FAKE_WIDTH, FAKE_HEIGHT, 1)
    );
    for (i, &v) in img.data().iter().enumerate() {
        let (x, y) = ((i % FAKE_WIDTH) as u64, (i / FAKE_WIDTH) as u64);
        let want = ((x + y + id) % 255) as f32;
        assert_eq!(
            v, want,
            "frame #{} (id {id}) pixel ({x}, {y}) is {v}, the simulator sent {want}: a \
             corrupt or stale buffer was returned as a good frame",
            frame.sequence
        );
    }
}

fn setting<'a>(
    settings: &'a [skinrig::rig::DeviceSetting],
    name: &str,
) -> &'a skinrig::rig::DeviceSetting {
    settings
        .iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no {name} in the recorded settings: {settings:#?}"))
}

/// Fires and receives one frame, retrying a dropped one (the simulator loses a frame now and
/// then on a loaded host) up to `attempts` times.
fn triggered_frame(cam: &mut AravisCamera, timeout: Duration, attempts: u32) -> Frame {
    let mut errors = Vec::new();
    for _ in 0..attempts {
        cam.software_trigger()
            .expect("the software trigger is sent");
        match cam.receive(timeout.as_nanos() as u64) {
            Ok(f) => return f,
            Err(e @ DeviceError::Timeout { .. }) => errors.push(e.to_string()),
            Err(e) => panic!("receive failed: {e}"),
        }
    }
    panic!(
        "no frame in {attempts} attempts: {errors:?}; {}",
        cam.statistics()
    );
}

// -------------------------------------------------------------------------------------------
// Tests
// -------------------------------------------------------------------------------------------

#[test]
fn listing_finds_the_simulator() {
    let _sim = Simulator::start(None);
    // Discovery is a UDP broadcast: a busy host may miss the answer once.
    let deadline = Instant::now() + Duration::from_secs(10);
    let found = loop {
        let devices = arv::list().expect("listing works");
        if let Some(d) = devices.iter().find(|d| d.id == FAKE_ID) {
            break d.clone();
        }
        assert!(
            Instant::now() < deadline,
            "{FAKE_ID} not listed within 10 s; listed: {devices:?}"
        );
    };
    eprintln!(
        "listed: {}",
        serde_json::to_string(&found).unwrap_or_default()
    );
    assert_eq!(found.address.as_deref(), Some(FAKE_ADDRESS));
    assert_eq!(found.vendor, "Aravis");
    assert_eq!(found.model, "Fake");
    assert_eq!(found.serial.as_deref(), Some("GV01"));
    assert_eq!(found.protocol, "GigEVision");
}

#[test]
fn settings_are_read_back_as_the_simulator_took_them() {
    let _sim = Simulator::start(None);

    // Refused before anything is set: an entry the camera lacks, a feature it lacks.
    let err = AravisCamera::open(
        &CameraConfig {
            pixel_format: Some("Mono12".into()),
            ..config()
        },
        Arc::new(SystemClock::new()),
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(err.contains("Mono12") && err.contains("Mono16"), "{err}");
    let err = AravisCamera::open(
        &CameraConfig {
            controls: BTreeMap::from([("NoSuchFeature".to_string(), 1)]),
            ..config()
        },
        Arc::new(SystemClock::new()),
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(err.contains("NoSuchFeature"), "{err}");

    let (mut cam, _clock) = open(&CameraConfig {
        pixel_format: Some("Mono16".into()),
        width: Some(256),
        height: Some(128),
        controls: BTreeMap::from([("BinningHorizontal".to_string(), 1)]),
        ..config()
    });
    let info = cam.info();
    assert_eq!(
        (info.width, info.height, info.channels, info.bit_depth),
        (256, 128, 1, 16)
    );

    // Outside the camera's range: refused (the simulator itself would take 1e9 µs).
    let err = cam
        .configure(&CameraSettings {
            exposure_us: 2e7,
            gain_db: 0.0,
        })
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        err.contains("ExposureTimeAbs") && err.contains("10000000"),
        "{err}"
    );
    let err = cam
        .configure(&CameraSettings {
            exposure_us: 1000.0,
            gain_db: -1.0,
        })
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("GainRaw"), "{err}");

    // Rounded by the camera: recorded as it reads back.
    let accepted = cam
        .configure(&CameraSettings {
            exposure_us: 33.3,
            gain_db: 3.7,
        })
        .expect("in-range settings are taken");
    eprintln!("{accepted:#?}");
    assert_eq!(accepted.exposure_us, 33.0);
    assert_eq!(accepted.gain_db, 3.0);
    let s = &accepted.settings;
    let exposure = setting(s, "ExposureTimeAbs");
    assert_eq!(exposure.requested.as_deref(), Some("33.3"));
    assert_eq!(exposure.accepted.as_deref(), Some("33"));
    assert!(exposure
        .note
        .as_deref()
        .is_some_and(|n| n.contains("rounded")));
    let gain = setting(s, "GainRaw");
    assert_eq!(gain.accepted.as_deref(), Some("3"));
    assert!(
        gain.note.as_deref().is_some_and(|n| n.contains("not dB")),
        "{gain:?}"
    );
    assert_eq!(
        setting(s, "PixelFormat").accepted.as_deref(),
        Some("Mono16")
    );
    assert_eq!(setting(s, "Width").accepted.as_deref(), Some("256"));
    assert_eq!(setting(s, "Height").accepted.as_deref(), Some("128"));
    assert_eq!(
        setting(s, "BinningHorizontal").accepted.as_deref(),
        Some("1")
    );
    // Features the simulator lacks are recorded as missing, not assumed.
    assert!(setting(s, "ExposureAuto").accepted.is_none());
    assert_eq!(setting(s, "GainAuto").accepted.as_deref(), Some("Off"));

    cam.set_trigger_mode(&TriggerMode::Software)
        .expect("software trigger mode");
    let s = cam.report();
    assert_eq!(
        setting(&s, "TriggerSelector").accepted.as_deref(),
        Some("FrameStart")
    );
    assert_eq!(
        setting(&s, "TriggerSource").accepted.as_deref(),
        Some("Software")
    );
    assert_eq!(setting(&s, "TriggerMode").accepted.as_deref(), Some("On"));
    assert_eq!(
        setting(&s, "AcquisitionMode").accepted.as_deref(),
        Some("Continuous")
    );
    assert_eq!(
        setting(&s, "GevSCPSPacketSize").accepted.as_deref(),
        Some("1400")
    );
    assert_eq!(
        setting(&s, "PayloadSize").accepted.as_deref(),
        Some("65536")
    );
    assert_eq!(
        setting(&s, "stream.packet_socket").accepted.as_deref(),
        Some("off")
    );
    let frame = triggered_frame(&mut cam, Duration::from_millis(500), 3);
    assert_eq!(
        (
            frame.image.width(),
            frame.image.height(),
            frame.image.channels()
        ),
        (256, 128, 1)
    );
    assert_eq!(frame.exposure_us, 33.0);
    assert!(frame
        .image
        .data()
        .iter()
        .all(|&v| (0.0..=65535.0).contains(&v)));
}

#[test]
fn software_triggered_frames_count_up_with_sane_timestamps() {
    let _sim = Simulator::start(None);
    let (mut cam, clock) = open(&config());
    cam.configure(&RAMP_SETTINGS).expect("configure");
    cam.set_trigger_mode(&TriggerMode::Software)
        .expect("software trigger mode");
    let allowance_ns = (RAMP_SETTINGS.exposure_us * 1e3) as u64 + cam.timestamp_margin_ns();
    let mut frames = Vec::new();
    for _ in 0..10 {
        let fired_ns = clock.now_ns();
        let frame = triggered_frame(&mut cam, Duration::from_millis(500), 3);
        let received_ns = clock.now_ns();
        // The frame's arrival (its estimate plus what was subtracted) lies between the
        // trigger and the return of receive; 2 ms for the µs stamp and clock read-outs.
        let arrival_ns = frame.exposure_start_ns + allowance_ns;
        assert!(
            arrival_ns + 2_000_000 >= fired_ns && arrival_ns <= received_ns + 2_000_000,
            "frame #{} arrived at {arrival_ns} ns, triggered at {fired_ns}, received by {received_ns}",
            frame.sequence
        );
        assert_is_the_ramp(&frame);
        frames.push(frame);
    }
    let ids: Vec<u64> = frames.iter().map(|f| f.sequence).collect();
    eprintln!("frame ids: {ids:?}; {}", cam.statistics());
    assert!(ids.windows(2).all(|w| w[1] > w[0]), "{ids:?}");
    assert!(frames
        .windows(2)
        .all(|w| w[1].exposure_start_ns > w[0].exposure_start_ns));
    assert!(frames.iter().all(|f| f.exposure_us == 10_000.0));
    assert_eq!(cam.statistics().delivered_frames, 10);
}

#[test]
fn free_run_unwraps_the_16_bit_frame_id() {
    let _sim = Simulator::start(None);
    let (mut cam, _clock) = open(&CameraConfig {
        frame_rate_hz: Some(200.0),
        buffers: 8,
        ..config()
    });
    cam.configure(&RAMP_SETTINGS).expect("configure");
    cam.set_trigger_mode(&TriggerMode::FreeRun)
        .expect("free-run mode");
    let first = cam
        .receive(1_000_000_000)
        .expect("a free-running frame within 1 s");
    assert!(
        (60_000..65_535).contains(&first.sequence),
        "the simulator's first frame id is {}; this test relies on arv-fake-gv-camera starting \
         near 65400 to cross the 16-bit wrap within a second",
        first.sequence
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut frames = vec![first];
    while frames.last().is_some_and(|f| f.sequence < 65_535 + 30) {
        assert!(
            Instant::now() < deadline,
            "free run too slow: {}",
            cam.statistics()
        );
        match cam.receive(500_000_000) {
            Ok(f) => frames.push(f),
            Err(DeviceError::Timeout { .. }) => {}
            Err(e) => panic!("{e}"),
        }
    }
    let ids: Vec<u64> = frames.iter().map(|f| f.sequence).collect();
    let lost: u64 = ids.windows(2).map(|w| w[1] - w[0] - 1).sum();
    eprintln!(
        "{} frames, ids {}..{} ({lost} lost); {}",
        ids.len(),
        ids[0],
        ids[ids.len() - 1],
        cam.statistics()
    );
    assert!(
        ids.windows(2).all(|w| w[1] > w[0]),
        "not increasing: {ids:?}"
    );
    for f in &frames {
        assert_is_the_ramp(f);
    }
    assert!(
        frames
            .windows(2)
            .all(|w| w[1].exposure_start_ns >= w[0].exposure_start_ns),
        "timestamps go back"
    );
}

#[test]
fn external_trigger_waits_for_a_line_the_simulator_never_pulses() {
    let _sim = Simulator::start(None);
    let (mut cam, _clock) = open(&config());
    cam.configure(&RAMP_SETTINGS).expect("configure");
    // The simulator's only line is Line0.
    let err = cam
        .set_trigger_mode(&TriggerMode::External {
            line: "Line1".into(),
        })
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("Line1") && err.contains("Line0"), "{err}");
    cam.set_trigger_mode(&TriggerMode::External {
        line: "Line0".into(),
    })
    .expect("external trigger on Line0 is accepted");
    let s = cam.report();
    assert_eq!(
        setting(&s, "TriggerSource").accepted.as_deref(),
        Some("Line0")
    );
    assert_eq!(setting(&s, "TriggerMode").accepted.as_deref(), Some("On"));
    assert_eq!(
        setting(&s, "TriggerActivation").accepted.as_deref(),
        Some("RisingEdge")
    );
    let t0 = Instant::now();
    match cam.receive(300_000_000) {
        Err(DeviceError::Timeout {
            waited_ms, what, ..
        }) => {
            eprintln!("waited {waited_ms:.0} ms for {what}");
            assert!(waited_ms >= 300.0, "{waited_ms}");
        }
        other => panic!("expected a timeout, got {other:?}"),
    }
    assert!(t0.elapsed() < Duration::from_secs(2));
    // A software trigger in external mode is the caller's mistake, said so.
    let err = cam
        .software_trigger()
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("external (Line0)"), "{err}");
}

/// Fires `n` software triggers and receives each; returns the frames and the timeouts.
fn lossy_run(cam: &mut AravisCamera, n: usize, timeout: Duration) -> (Vec<Frame>, Vec<String>) {
    let mut frames = Vec::new();
    let mut timeouts = Vec::new();
    for _ in 0..n {
        cam.software_trigger()
            .expect("the software trigger is sent");
        match cam.receive(timeout.as_nanos() as u64) {
            Ok(f) => frames.push(f),
            Err(e @ DeviceError::Timeout { .. }) => timeouts.push(e.to_string()),
            Err(e) => panic!("receive failed: {e}"),
        }
    }
    (frames, timeouts)
}

#[test]
fn moderate_packet_loss_loses_frames_and_never_returns_a_bad_one() {
    // 5 of 1000 packets lost: a 512x512 Mono8 frame is ~190 packets, so ~40% of frames
    // arrive whole and the others lose a packet (the simulator does not resend).
    let _sim = Simulator::start(Some(5));
    let (mut cam, _clock) = open(&config());
    cam.configure(&RAMP_SETTINGS).expect("configure");
    cam.set_trigger_mode(&TriggerMode::Software)
        .expect("software trigger mode");
    let t0 = Instant::now();
    let (frames, timeouts) = lossy_run(&mut cam, 20, Duration::from_millis(400));
    let stats = cam.statistics();
    let ids: Vec<u64> = frames.iter().map(|f| f.sequence).collect();
    eprintln!(
        "-r 5: {} frames {ids:?}, {} timeouts in {:.1} s; {stats}",
        frames.len(),
        timeouts.len(),
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(frames.len() + timeouts.len(), 20);
    assert!(!frames.is_empty(), "no frame at all at 0.5% loss: {stats}");
    assert!(stats.missing_packets > 0, "{stats}");
    assert!(stats.discarded_total() > 0, "{stats}");
    // Every frame id the camera used is either delivered or a gap: a discarded buffer's id
    // is not reused.
    assert!(ids.windows(2).all(|w| w[1] > w[0]), "{ids:?}");
    for f in &frames {
        assert_is_the_ramp(f);
    }
    assert_eq!(stats.delivered_frames, frames.len() as u64);
    // The same counters through the Camera trait, as `skinrig camera test` prints them.
    let by_name = Camera::stream_stats(&cam);
    assert_eq!(
        by_name.get("n_missing_packets"),
        Some(&stats.missing_packets)
    );
    assert_eq!(
        by_name.get("delivered_frames"),
        Some(&(frames.len() as u64))
    );
    assert_eq!(
        by_name.get("discarded_Timeout").copied().unwrap_or(0)
            + by_name
                .get("discarded_MissingPackets")
                .copied()
                .unwrap_or(0),
        stats.discarded_total()
    );
}

#[test]
fn heavy_packet_loss_is_a_clear_timeout_not_a_hang() {
    // 30 of 1000: a frame of ~190 packets arrives whole 0.3% of the time.
    let _sim = Simulator::start(Some(30));
    let (mut cam, _clock) = open(&config());
    cam.configure(&RAMP_SETTINGS).expect("configure");
    cam.set_trigger_mode(&TriggerMode::Software)
        .expect("software trigger mode");
    let t0 = Instant::now();
    let (frames, timeouts) = lossy_run(&mut cam, 5, Duration::from_millis(400));
    let elapsed = t0.elapsed();
    let stats = cam.statistics();
    eprintln!(
        "-r 30: {} frames, {} timeouts in {:.1} s; {stats}; first timeout: {:?}",
        frames.len(),
        timeouts.len(),
        elapsed.as_secs_f64(),
        timeouts.first()
    );
    assert!(
        timeouts.len() >= 4,
        "{} frames got through at 3% loss",
        frames.len()
    );
    assert!(
        timeouts.iter().any(|t| t.contains("incomplete buffer")),
        "the timeout does not say frames arrived incomplete: {timeouts:?}"
    );
    assert!(
        stats.missing_packets > 0 && stats.discarded_total() > 0,
        "{stats}"
    );
    assert!(elapsed < Duration::from_secs(10), "took {elapsed:?}");
    for f in &frames {
        assert_is_the_ramp(f);
    }
}

#[test]
fn a_camera_that_dies_mid_stream_is_a_clear_error() {
    let mut sim = Simulator::start(None);
    let (mut cam, _clock) = open(&config());
    cam.configure(&RAMP_SETTINGS).expect("configure");
    cam.set_trigger_mode(&TriggerMode::Software)
        .expect("software trigger mode");
    for _ in 0..3 {
        triggered_frame(&mut cam, Duration::from_millis(500), 3);
    }
    sim.kill();
    let t0 = Instant::now();
    match cam.receive(300_000_000) {
        Err(DeviceError::Timeout { .. }) | Err(DeviceError::Disconnected { .. }) => {}
        other => panic!("expected a timeout or a disconnection, got {other:?}"),
    }
    // The trigger is a GVCP write: Aravis retries it, then gives up.
    let err = cam
        .software_trigger()
        .expect_err("a trigger to a dead camera fails");
    eprintln!("after {:.1} s: {err}", t0.elapsed().as_secs_f64());
    assert!(
        matches!(
            err,
            DeviceError::Timeout { .. } | DeviceError::Disconnected { .. }
        ),
        "{err:?}"
    );
    assert!(t0.elapsed() < Duration::from_secs(15), "{:?}", t0.elapsed());
    // Aravis' own release of a dead camera waits on GVCP timeouts (about 10 s); the camera
    // hands that to a thread, so closing it does not hold the caller.
    let t1 = Instant::now();
    drop(cam);
    eprintln!(
        "closing the dead camera took {:.3} s",
        t1.elapsed().as_secs_f64()
    );
    assert!(t1.elapsed() < Duration::from_secs(3), "{:?}", t1.elapsed());
}

/// A projector that shows nothing: presents at once.
struct StillProjector {
    clock: Arc<dyn Clock>,
    patterns: usize,
}

impl Projector for StillProjector {
    fn info(&self) -> ProjectorInfo {
        ProjectorInfo {
            name: "still projector".into(),
            width: 1,
            height: 1,
            refresh_hz: None,
            origin_px: None,
        }
    }
    fn upload(&mut self, patterns: &[PatternRaster]) -> Result<(), DeviceError> {
        self.patterns = patterns.len();
        Ok(())
    }
    fn show(&mut self, index: usize) -> Result<Presented, DeviceError> {
        if index >= self.patterns {
            return Err(DeviceError::NoSuchPattern {
                device: "still projector".into(),
                index,
                count: self.patterns,
            });
        }
        let t = self.clock.now_ns();
        Ok(Presented {
            index,
            submitted_ns: t,
            presented_ns: t,
        })
    }
}

#[test]
fn the_capture_loop_runs_through_the_simulator() {
    let _sim = Simulator::start(None);
    let (cam, clock) = open(&config());
    let mut projector = StillProjector {
        clock: clock.clone(),
        patterns: 0,
    };
    let rasters: Vec<PatternRaster> = (0..5)
        .map(|i| PatternRaster {
            name: format!("p{i}"),
            width: 1,
            height: 1,
            data: vec![0],
        })
        .collect();
    projector.upload(&rasters).expect("upload");
    let mut rig = Rig::new(
        Box::new(projector),
        Box::new(cam),
        Box::new(SoftwareTrigger::default()),
        clock,
    )
    .expect("the rig opens: the camera goes into software trigger mode");
    // The simulator sends a frame as soon as it sees the trigger (it does not expose), so the
    // exposure is kept short: the estimate (arrival - exposure - margin) then stays within the
    // capture loop's 5 ms tolerance before the trigger.
    let exposure_us = 1000.0;
    let accepted = rig
        .camera
        .configure(&CameraSettings {
            exposure_us,
            gain_db: 0.0,
        })
        .expect("configure");
    let settings = CaptureSettings {
        settle_ms: 5.0,
        receive_timeout_ms: 500.0,
        ..CaptureSettings::default()
    };
    let mut sequences = Vec::new();
    for (i, r) in rasters.iter().enumerate() {
        let captured = capture_pattern(&mut rig, i, &r.name, accepted.exposure_us, &settings)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(captured.pattern_index, i);
        assert!(captured.frame.exposure_start_ns + 5_000_000 >= captured.triggered_ns);
        sequences.push((captured.frame.sequence, captured.attempt, captured.faults));
    }
    eprintln!("captured (sequence, attempt, faults): {sequences:?}");
    assert!(
        sequences.windows(2).all(|w| w[1].0 > w[0].0),
        "{sequences:?}"
    );
}
