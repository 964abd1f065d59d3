//! The window host: winit's event loop on one thread, commands from others.
//!
//! winit allows one event loop per process and wants it on the main thread on most platforms,
//! so the loop is the process's display server connection for its whole life: [`run_host`]
//! runs it on the calling thread and the caller's work on a worker thread. The worker (a
//! session now, the daemon later) sends [`Command`]s through an event-loop proxy and waits on a
//! reply channel with a timeout, so a hung display is a [`DeviceError::Timeout`], not a hang.

use std::collections::HashMap;
use std::sync::mpsc::{sync_channel, RecvTimeoutError, Sender, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use winit::application::ApplicationHandler;
use winit::dpi::{PhysicalPosition, PhysicalSize};
use winit::event::{ElementState, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop, EventLoopProxy};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Fullscreen, Window, WindowId};

use super::gpu::{Gpu, GpuInfo};
use super::{select_monitor, KeyAction, MonitorInfo, Pacer, RenderStats, WindowSettings};
use crate::rig::clock::Clock;
use crate::rig::{DeviceError, PatternRaster, Presented, Projector, ProjectorInfo};

const DEVICE: &str = "projector window";

fn failed(reason: impl Into<String>) -> DeviceError {
    DeviceError::Failed {
        device: DEVICE.into(),
        reason: reason.into(),
    }
}

fn ms(v: f64) -> Duration {
    Duration::from_secs_f64((v / 1e3).clamp(0.0, 86_400.0))
}

struct Opened {
    id: u64,
    info: ProjectorInfo,
    monitor: MonitorInfo,
    gpu: GpuInfo,
    reused: bool,
}

enum Command {
    Monitors(SyncSender<Vec<MonitorInfo>>),
    Open {
        settings: Box<WindowSettings>,
        clock: Arc<dyn Clock>,
        keys: Option<Sender<KeyAction>>,
        reply: SyncSender<Result<Opened, DeviceError>>,
    },
    Upload {
        id: u64,
        rasters: Vec<PatternRaster>,
        reply: SyncSender<Result<(), DeviceError>>,
    },
    Show {
        id: u64,
        index: Option<usize>,
        reply: SyncSender<Result<Presented, DeviceError>>,
    },
    Stats {
        id: u64,
        reply: SyncSender<Option<RenderStats>>,
    },
    Close {
        id: u64,
        reply: SyncSender<()>,
    },
    Exit,
}

static CURRENT: Mutex<Option<WindowHost>> = Mutex::new(None);

/// The running host, while [`run_host`] runs: how `rig::open` reaches the window.
pub fn current_host() -> Option<WindowHost> {
    CURRENT.lock().ok().and_then(|h| h.clone())
}

/// A handle to the event loop, usable from any thread.
#[derive(Clone)]
pub struct WindowHost {
    proxy: EventLoopProxy<Command>,
}

impl std::fmt::Debug for WindowHost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("WindowHost")
    }
}

impl WindowHost {
    fn call<T>(
        &self,
        what: &str,
        timeout: Duration,
        make: impl FnOnce(SyncSender<T>) -> Command,
    ) -> Result<T, DeviceError> {
        let (tx, rx) = sync_channel(1);
        self.proxy
            .send_event(make(tx))
            .map_err(|_| failed(format!("{what}: the window host has exited")))?;
        rx.recv_timeout(timeout).map_err(|e| match e {
            RecvTimeoutError::Timeout => DeviceError::Timeout {
                device: DEVICE.into(),
                what: what.into(),
                waited_ms: timeout.as_secs_f64() * 1e3,
            },
            RecvTimeoutError::Disconnected => {
                failed(format!("{what}: the window host dropped the request"))
            }
        })
    }

    /// The monitors the window system reports, in `skinrig monitors` order.
    pub fn monitors(&self) -> Result<Vec<MonitorInfo>, DeviceError> {
        self.call(
            "listing monitors",
            Duration::from_secs(10),
            Command::Monitors,
        )
    }

    /// Opens a full-screen projector window on the configured monitor, or takes over the window
    /// already up there with the same backend (a previous session's: the window stays up
    /// between sessions). Key presses in it go to `keys` if given.
    pub fn open_projector(
        &self,
        settings: &WindowSettings,
        clock: Arc<dyn Clock>,
        keys: Option<Sender<KeyAction>>,
    ) -> Result<WindowProjector, DeviceError> {
        settings.validate().map_err(failed)?;
        let opened = self.call(
            "opening the window",
            ms(settings.open_timeout_ms),
            |reply| Command::Open {
                settings: Box::new(settings.clone()),
                clock,
                keys,
                reply,
            },
        )??;
        Ok(WindowProjector {
            host: self.clone(),
            id: opened.id,
            info: opened.info,
            monitor: opened.monitor,
            gpu: opened.gpu,
            reused: opened.reused,
            show_timeout: ms(settings.show_timeout_ms),
        })
    }
}

/// A projector window: a [`Projector`] whose calls run on the event loop. Dropping it leaves
/// the window up (the daemon keeps it between sessions); [`WindowProjector::close`] closes it.
pub struct WindowProjector {
    host: WindowHost,
    id: u64,
    info: ProjectorInfo,
    monitor: MonitorInfo,
    gpu: GpuInfo,
    reused: bool,
    show_timeout: Duration,
}

impl WindowProjector {
    /// The host's id of the window (the same for every projector on one window).
    pub fn window_id(&self) -> u64 {
        self.id
    }

    /// Whether this projector took over a window that was already up.
    pub fn reused(&self) -> bool {
        self.reused
    }

    /// The monitor the window fills.
    pub fn monitor(&self) -> &MonitorInfo {
        &self.monitor
    }

    /// The adapter, backend and surface format in use.
    pub fn gpu(&self) -> &GpuInfo {
        &self.gpu
    }

    /// Shows black (no pattern); the returned `index` is `usize::MAX`.
    pub fn show_black(&mut self) -> Result<Presented, DeviceError> {
        let id = self.id;
        self.host
            .call("showing black", self.show_timeout, |reply| Command::Show {
                id,
                index: None,
                reply,
            })?
    }

    /// Uploads and draws so far.
    pub fn stats(&self) -> Result<RenderStats, DeviceError> {
        let id = self.id;
        self.host
            .call("reading stats", Duration::from_secs(5), |reply| {
                Command::Stats { id, reply }
            })?
            .ok_or_else(|| failed("the window is closed"))
    }

    /// Closes the window.
    pub fn close(self) -> Result<(), DeviceError> {
        let id = self.id;
        self.host
            .call("closing the window", Duration::from_secs(5), |reply| {
                Command::Close { id, reply }
            })
    }
}

impl Projector for WindowProjector {
    fn info(&self) -> ProjectorInfo {
        self.info.clone()
    }

    fn upload(&mut self, patterns: &[PatternRaster]) -> Result<(), DeviceError> {
        let id = self.id;
        // Uploading is a copy per pattern; allow for large sets on a software GPU.
        let timeout = self.show_timeout + Duration::from_millis(50 * patterns.len() as u64);
        self.host
            .call("uploading patterns", timeout, |reply| Command::Upload {
                id,
                rasters: patterns.to_vec(),
                reply,
            })?
    }

    fn show(&mut self, index: usize) -> Result<Presented, DeviceError> {
        let id = self.id;
        self.host
            .call("presenting a pattern", self.show_timeout, |reply| {
                Command::Show {
                    id,
                    index: Some(index),
                    reply,
                }
            })?
            .map(|p| Presented { index, ..p })
    }
}

/// Runs winit's event loop on this thread and `work` on a new one; returns `work`'s result
/// once it has finished (the loop then exits and its windows close). Once per process.
pub fn run_host<R: Send + 'static>(
    work: impl FnOnce(WindowHost) -> R + Send + 'static,
) -> Result<R, DeviceError> {
    let mut builder = EventLoop::<Command>::with_user_event();
    #[cfg(all(unix, not(target_os = "macos")))]
    {
        // Tests and the daemon may run the loop off the main thread; X11 allows it.
        use winit::platform::x11::EventLoopBuilderExtX11;
        builder.with_any_thread(true);
    }
    let event_loop = builder.build().map_err(|e| {
        let display = std::env::var("DISPLAY").unwrap_or_else(|_| "<unset>".into());
        failed(format!(
            "cannot connect to the display server (DISPLAY={display}): {e}; the projector \
             window needs an X server (a desktop session, or Xvfb for tests)"
        ))
    })?;
    event_loop.set_control_flow(ControlFlow::Wait);
    let proxy = event_loop.create_proxy();
    let host = WindowHost {
        proxy: proxy.clone(),
    };
    if let Ok(mut c) = CURRENT.lock() {
        *c = Some(host.clone());
    }
    let worker = std::thread::Builder::new()
        .name("skinrig-work".into())
        .spawn(move || {
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(host)));
            let _ = proxy.send_event(Command::Exit);
            result
        })
        .map_err(|e| failed(format!("cannot start the worker thread: {e}")))?;
    let mut app = App::default();
    let run = event_loop.run_app(&mut app);
    if let Ok(mut c) = CURRENT.lock() {
        *c = None;
    }
    // Pending replies are dropped with the app, so a worker still waiting gets an error.
    drop(app);
    let joined = worker.join();
    match joined {
        Ok(Ok(r)) => {
            run.map_err(|e| failed(format!("event loop: {e}")))?;
            Ok(r)
        }
        Ok(Err(panic)) | Err(panic) => std::panic::resume_unwind(panic),
    }
}

struct Screen {
    window: Arc<Window>,
    gpu: Gpu,
    info: ProjectorInfo,
    monitor: MonitorInfo,
    settings: WindowSettings,
    clock: Arc<dyn Clock>,
    pacer: Pacer,
    current: Option<usize>,
    keys: Option<Sender<KeyAction>>,
}

#[derive(Default)]
struct App {
    screens: HashMap<u64, Screen>,
    by_window: HashMap<WindowId, u64>,
    next_id: u64,
}

fn monitor_list(event_loop: &ActiveEventLoop) -> Vec<MonitorInfo> {
    event_loop
        .available_monitors()
        .enumerate()
        .map(|(index, m)| {
            let pos = m.position();
            let size = m.size();
            MonitorInfo {
                index,
                name: m.name().unwrap_or_else(|| format!("monitor-{index}")),
                x: pos.x,
                y: pos.y,
                width: size.width,
                height: size.height,
                refresh_hz: m
                    .refresh_rate_millihertz()
                    .filter(|mhz| *mhz > 0)
                    .map(|mhz| f64::from(mhz) / 1e3),
                scale_factor: m.scale_factor(),
            }
        })
        .collect()
}

impl App {
    fn open(
        &mut self,
        event_loop: &ActiveEventLoop,
        settings: WindowSettings,
        clock: Arc<dyn Clock>,
        keys: Option<Sender<KeyAction>>,
    ) -> Result<Opened, DeviceError> {
        let monitors = monitor_list(event_loop);
        let monitor = select_monitor(&monitors, &settings.monitor)?;
        let pacer = Pacer::new(match monitor.refresh_hz {
            Some(_) => None,
            None => Some(settings.pace_hz),
        });
        let same_window = |s: &Screen| {
            s.monitor == monitor
                && s.settings.backend == settings.backend
                && s.settings.allow_srgb == settings.allow_srgb
        };
        if let Some((&id, s)) = self.screens.iter_mut().find(|(_, s)| same_window(s)) {
            // A new session on a window that stayed up: keep its GPU state, take the new
            // session's clock, keys and settings; its patterns are replaced at upload.
            s.settings = settings;
            s.clock = clock;
            s.keys = keys;
            s.pacer = pacer;
            return Ok(Opened {
                id,
                info: s.info.clone(),
                monitor: s.monitor.clone(),
                gpu: s.gpu.info().clone(),
                reused: true,
            });
        }
        let handle = event_loop
            .available_monitors()
            .nth(monitor.index)
            .ok_or_else(|| failed(format!("monitor {} disappeared", monitor.index)))?;
        let position = PhysicalPosition::new(monitor.x, monitor.y);
        let size = PhysicalSize::new(monitor.width, monitor.height);
        // Position and size explicitly as well as fullscreen: without a window manager the
        // fullscreen request alone only moves an 800x600 window.
        let attributes = Window::default_attributes()
            .with_title("skinrig projector")
            .with_decorations(false)
            .with_resizable(false)
            .with_position(position)
            .with_inner_size(size)
            .with_fullscreen(Some(Fullscreen::Borderless(Some(handle))));
        let window = Arc::new(
            event_loop
                .create_window(attributes)
                .map_err(|e| failed(format!("cannot create the window: {e}")))?,
        );
        window.set_cursor_visible(false);
        if (window.scale_factor() - 1.0).abs() > 1e-9 {
            // Sizes here are physical pixels throughout, so scaling changes nothing drawn.
            tracing::info!(
                scale = window.scale_factor(),
                "window system scale factor ignored: sizes are physical pixels"
            );
        }
        wait_for_geometry(&window, position, size, &settings);
        let inner = window.inner_size();
        let mut gpu = Gpu::new(
            Box::new(event_loop.owned_display_handle()),
            window.clone(),
            (inner.width, inner.height),
            settings.backend,
            settings.allow_srgb,
        )?;
        gpu.resize(monitor.width, monitor.height);
        gpu.draw(None)?;
        let id = self.next_id;
        self.next_id += 1;
        let pacing = match monitor.refresh_hz {
            Some(hz) => format!("vsync {hz:.2} Hz"),
            None => format!("paced {} Hz (no refresh rate)", settings.pace_hz),
        };
        let g = gpu.info();
        // The name is what the manifest records of the display path, as accepted.
        let info = ProjectorInfo {
            name: format!(
                "window on {}: {} {}, {} {}, {pacing}",
                monitor.name, g.backend, g.adapter, g.surface_format, g.present_mode
            ),
            width: monitor.width,
            height: monitor.height,
            refresh_hz: monitor.refresh_hz,
            origin_px: Some([monitor.x, monitor.y]),
        };
        let opened = Opened {
            id,
            info: info.clone(),
            monitor: monitor.clone(),
            gpu: gpu.info().clone(),
            reused: false,
        };
        self.by_window.insert(window.id(), id);
        self.screens.insert(
            id,
            Screen {
                window,
                gpu,
                info,
                monitor,
                settings,
                clock,
                pacer,
                current: None,
                keys,
            },
        );
        Ok(opened)
    }

    fn screen(&mut self, id: u64) -> Result<&mut Screen, DeviceError> {
        self.screens
            .get_mut(&id)
            .ok_or_else(|| failed(format!("window {id} is closed")))
    }
}

/// Waits (bounded) until the X server reports the window at the monitor's place and size,
/// re-asking once; a window manager may take a few events to comply.
fn wait_for_geometry(
    window: &Window,
    position: PhysicalPosition<i32>,
    size: PhysicalSize<u32>,
    settings: &WindowSettings,
) {
    let deadline = std::time::Instant::now() + ms(settings.open_timeout_ms.min(3_000.0));
    let mut asked_again = false;
    loop {
        let placed = window
            .outer_position()
            .map(|p| p == position)
            .unwrap_or(true);
        if window.inner_size() == size && placed {
            return;
        }
        if std::time::Instant::now() >= deadline {
            tracing::warn!(
                want = ?(position, size),
                got = ?(window.outer_position().ok(), window.inner_size()),
                "projector window is not (yet) where it was asked to be"
            );
            return;
        }
        if !asked_again {
            let _ = window.request_inner_size(size);
            window.set_outer_position(position);
            asked_again = true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

impl Screen {
    fn show(&mut self, index: Option<usize>) -> Result<Presented, DeviceError> {
        let submitted_ns = self.clock.now_ns();
        let slot = self.pacer.next_slot(submitted_ns);
        self.clock.sleep_until_ns(slot);
        self.gpu.draw(index)?;
        let presented_ns = self.clock.now_ns();
        self.pacer.presented(presented_ns);
        self.current = index;
        Ok(Presented {
            index: index.unwrap_or(usize::MAX),
            submitted_ns,
            presented_ns,
        })
    }
}

impl ApplicationHandler<Command> for App {
    fn resumed(&mut self, _event_loop: &ActiveEventLoop) {}

    fn user_event(&mut self, event_loop: &ActiveEventLoop, command: Command) {
        match command {
            Command::Monitors(reply) => {
                let _ = reply.send(monitor_list(event_loop));
            }
            Command::Open {
                settings,
                clock,
                keys,
                reply,
            } => {
                let _ = reply.send(self.open(event_loop, *settings, clock, keys));
            }
            Command::Upload { id, rasters, reply } => {
                let r = self.screen(id).and_then(|s| {
                    let monitor = (s.monitor.width, s.monitor.height);
                    let (placement, offset) = (s.settings.placement, s.settings.offset_px);
                    s.current = None;
                    s.gpu.upload(&rasters, monitor, placement, offset)
                });
                let _ = reply.send(r);
            }
            Command::Show { id, index, reply } => {
                let _ = reply.send(self.screen(id).and_then(|s| s.show(index)));
            }
            Command::Stats { id, reply } => {
                let _ = reply.send(self.screens.get(&id).map(|s| s.gpu.stats()));
            }
            Command::Close { id, reply } => {
                if let Some(s) = self.screens.remove(&id) {
                    self.by_window.remove(&s.window.id());
                }
                let _ = reply.send(());
            }
            Command::Exit => event_loop.exit(),
        }
    }

    fn window_event(
        &mut self,
        _event_loop: &ActiveEventLoop,
        window: WindowId,
        event: WindowEvent,
    ) {
        let Some(id) = self.by_window.get(&window).copied() else {
            return;
        };
        let Some(s) = self.screens.get_mut(&id) else {
            return;
        };
        match event {
            WindowEvent::Resized(size) => {
                s.gpu.resize(size.width, size.height);
                if (size.width, size.height) != (s.monitor.width, s.monitor.height) {
                    tracing::warn!(
                        got = ?(size.width, size.height),
                        monitor = ?(s.monitor.width, s.monitor.height),
                        "projector window resized away from its monitor's size"
                    );
                }
                s.window.request_redraw();
            }
            WindowEvent::RedrawRequested => {
                // An expose: repaint what is showing (untimed).
                if let Err(e) = s.gpu.draw(s.current) {
                    tracing::warn!("repaint failed: {e}");
                }
            }
            WindowEvent::CloseRequested => {
                tracing::warn!("ignoring a request to close the projector window");
            }
            WindowEvent::KeyboardInput { event, .. } if event.state == ElementState::Pressed => {
                let action = match &event.logical_key {
                    Key::Named(NamedKey::ArrowRight | NamedKey::Space | NamedKey::PageDown) => {
                        Some(KeyAction::Next)
                    }
                    Key::Named(NamedKey::ArrowLeft | NamedKey::Backspace | NamedKey::PageUp) => {
                        Some(KeyAction::Previous)
                    }
                    Key::Named(NamedKey::Escape) => Some(KeyAction::Quit),
                    Key::Character(c) if c.as_str() == "q" => Some(KeyAction::Quit),
                    _ => None,
                };
                if let (Some(a), Some(keys)) = (action, &s.keys) {
                    let _ = keys.send(a);
                }
            }
            _ => {}
        }
    }
}
