//! A camera that grabs a rectangle of the X11 screen (cargo feature `screen`).
//!
//! It lets the whole capture loop run through the real projector window in CI: the window
//! projector shows a pattern full-screen on one monitor, and this camera grabs that monitor's
//! area from the X server, so a frame holds exactly the drive values the window put on screen.
//! The window projector opens it with its window's rectangle ([`ScreenCamera::open`]).
//!
//! How a grab works: [`Camera::software_trigger`] sends one core `GetImage` request (`ZPixmap`, all
//! planes) for the rectangle on the root window, decodes the reply and queues the frame;
//! [`Camera::receive`] pops it. The X server handles one request at a time, so one `GetImage`
//! never shows half of another client's drawing. The reply's layout comes from the server's
//! setup: the pixmap format of the root depth (bits per pixel, scanline pad), the image byte
//! order, and the root visual's red/green/blue masks. Handled: TrueColor with 8 contiguous bits
//! per channel at 24 or 32 bits per pixel, either byte order (Xvfb, Xorg with any 24-bit
//! driver); anything else (depth 30, 16-bit 565, PseudoColor) is a [`DeviceError::Failed`]
//! naming what the server offers.
//!
//! Large grabs: the request is small and X11 replies are not bound by the maximum request
//! length (a reply's length field counts 4-byte units in 32 bits), so a full 1920×1080×32 bpp
//! grab (8 MB) is one reply. Only a grab whose reply would exceed [`MAX_REPLY_BYTES`] is split
//! into horizontal strips, one request each, which gives up the one-request atomicity.
//!
//! Values: the 8-bit drive values as `f32` DN, `bit_depth` 8, no black offset. With 3 channels
//! the image is R, G, B. With 1 channel, a grey pixel (R = G = B, what patterns are) gives that
//! value exactly; a coloured pixel gives its Rec. 709 luma `0.2126 R + 0.7152 G + 0.0722 B`
//! (what a monochrome sensor roughly sees), unrounded.
//!
//! Timing: a grab is instantaneous. [`Camera::configure`] accepts any positive exposure as
//! nominal (it is recorded in each frame and changes nothing), and only gain 0 dB.
//! `exposure_start_ns` is the rig clock just before the request is sent.

use std::collections::VecDeque;
use std::sync::Arc;

use x11rb::connection::Connection;
use x11rb::protocol::xproto::{ConnectionExt, ImageFormat, ImageOrder, VisualClass, Window};
use x11rb::rust_connection::RustConnection;

use super::{
    AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, Frame, TimestampKind, TriggerMode,
};
use crate::image::Image;
use crate::rig::clock::Clock;
use crate::rig::DeviceError;

/// Replies larger than this are fetched in strips (several `GetImage` requests).
pub const MAX_REPLY_BYTES: usize = 64 << 20;

/// A rectangle of the X screen in root-window pixels (the window projector's area).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScreenRect {
    /// Left edge, root-window pixels.
    pub x: i32,
    /// Top edge, root-window pixels.
    pub y: i32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl std::fmt::Display for ScreenRect {
    /// X geometry notation: `WxH+X+Y`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}{:+}{:+}", self.width, self.height, self.x, self.y)
    }
}

/// How the server lays out a ZPixmap of the root depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PixelLayout {
    depth: u8,
    bytes_per_pixel: usize,
    scanline_pad_bits: usize,
    msb_first: bool,
    /// Bit offsets of the red, green and blue bytes within the pixel value.
    shifts: [u32; 3],
}

impl PixelLayout {
    fn stride(&self, width: usize) -> usize {
        let bits = width * self.bytes_per_pixel * 8;
        bits.div_ceil(self.scanline_pad_bits) * self.scanline_pad_bits / 8
    }
}

/// The 8-bit mask's shift, or `None` when the mask is not 8 contiguous bits.
fn mask_shift(mask: u32) -> Option<u32> {
    let shift = mask.trailing_zeros();
    (shift < 32 && mask >> shift == 0xff).then_some(shift)
}

/// The layout of the screen's root visual, or what is unsupported about it.
fn pixel_layout(
    setup: &x11rb::protocol::xproto::Setup,
    screen: usize,
) -> Result<PixelLayout, String> {
    let root = setup.roots.get(screen).ok_or_else(|| {
        format!(
            "screen {screen} does not exist ({} screens)",
            setup.roots.len()
        )
    })?;
    let visual = root
        .allowed_depths
        .iter()
        .filter(|d| d.depth == root.root_depth)
        .flat_map(|d| d.visuals.iter())
        .find(|v| v.visual_id == root.root_visual)
        .ok_or_else(|| {
            format!(
                "root visual {:#x} not listed in the setup",
                root.root_visual
            )
        })?;
    if visual.class != VisualClass::TRUE_COLOR {
        return Err(format!(
            "root visual class {:?} is not handled (TrueColor only)",
            visual.class
        ));
    }
    let shifts = match (
        mask_shift(visual.red_mask),
        mask_shift(visual.green_mask),
        mask_shift(visual.blue_mask),
    ) {
        (Some(r), Some(g), Some(b)) => [r, g, b],
        _ => {
            return Err(format!(
                "root visual masks red {:#x} green {:#x} blue {:#x} are not 8 bits a channel \
                 (depth {})",
                visual.red_mask, visual.green_mask, visual.blue_mask, root.root_depth
            ))
        }
    };
    let format = setup
        .pixmap_formats
        .iter()
        .find(|f| f.depth == root.root_depth)
        .ok_or_else(|| format!("no pixmap format for the root depth {}", root.root_depth))?;
    let bpp = usize::from(format.bits_per_pixel);
    if bpp != 24 && bpp != 32 {
        return Err(format!(
            "{bpp} bits per pixel at depth {} is not handled (24 or 32)",
            root.root_depth
        ));
    }
    if shifts.iter().any(|&s| s + 8 > bpp as u32) {
        return Err(format!(
            "channel masks do not fit in {bpp} bits per pixel (shifts {shifts:?})"
        ));
    }
    let pad = usize::from(format.scanline_pad);
    if pad == 0 || pad % 8 != 0 {
        return Err(format!("scanline pad of {pad} bits is not handled"));
    }
    Ok(PixelLayout {
        depth: root.root_depth,
        bytes_per_pixel: bpp / 8,
        scanline_pad_bits: pad,
        msb_first: setup.image_byte_order == ImageOrder::MSB_FIRST,
        shifts,
    })
}

/// Appends `rows` rows of `width` pixels from ZPixmap `data` to `out`, `channels` (1 or 3)
/// samples a pixel.
fn decode_rows(
    data: &[u8],
    width: usize,
    rows: usize,
    layout: &PixelLayout,
    channels: usize,
    out: &mut Vec<f32>,
) -> Result<(), String> {
    let stride = layout.stride(width);
    let needed = stride * rows;
    if data.len() < needed {
        return Err(format!(
            "GetImage reply holds {} bytes, {width}x{rows} at stride {stride} needs {needed}",
            data.len()
        ));
    }
    let bpp = layout.bytes_per_pixel;
    for row in data.chunks_exact(stride).take(rows) {
        for px in row[..width * bpp].chunks_exact(bpp) {
            let value = px.iter().enumerate().fold(0u32, |acc, (i, &b)| {
                let shift = if layout.msb_first { bpp - 1 - i } else { i };
                acc | u32::from(b) << (8 * shift)
            });
            let [r, g, b] = layout.shifts.map(|s| ((value >> s) & 0xff) as u8);
            if channels == 3 {
                out.extend([f32::from(r), f32::from(g), f32::from(b)]);
            } else if r == g && g == b {
                out.push(f32::from(g));
            } else {
                out.push(0.2126 * f32::from(r) + 0.7152 * f32::from(g) + 0.0722 * f32::from(b));
            }
        }
    }
    Ok(())
}

/// Grabs a rectangle of an X screen as camera frames. See the module documentation.
pub struct ScreenCamera {
    conn: RustConnection,
    root: Window,
    display: String,
    rect: ScreenRect,
    channels: usize,
    layout: PixelLayout,
    clock: Arc<dyn Clock>,
    exposure_us: f64,
    delivered: u64,
    queue: VecDeque<Frame>,
    max_reply_bytes: usize,
}

impl ScreenCamera {
    /// Connects to `display` (`None`: `$DISPLAY`) and checks that `rect` lies on its screen and
    /// that the server's pixel format is one this camera decodes. `channels`: 1 (grey) or 3
    /// (R, G, B). Frames carry `clock`'s time; pass the rig's clock.
    pub fn open(
        display: Option<&str>,
        rect: ScreenRect,
        channels: usize,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, DeviceError> {
        let display_name = display
            .map(str::to_string)
            .or_else(|| std::env::var("DISPLAY").ok())
            .unwrap_or_else(|| "(DISPLAY unset)".into());
        let fail = |reason: String| DeviceError::Failed {
            device: format!("screen camera on X display {display_name}"),
            reason,
        };
        if channels != 1 && channels != 3 {
            return Err(fail(format!(
                "channels = {channels}: must be 1 (grey) or 3 (R, G, B)"
            )));
        }
        if rect.width == 0 || rect.height == 0 {
            return Err(fail(format!("rect {rect} is empty")));
        }
        let (conn, screen) =
            x11rb::connect(display).map_err(|e| fail(format!("cannot connect: {e}")))?;
        let layout = pixel_layout(conn.setup(), screen).map_err(fail)?;
        let root = match conn.setup().roots.get(screen) {
            Some(s) => s.root,
            None => return Err(fail(format!("screen {screen} is not in the setup"))),
        };
        // The setup's size is stale after a RandR resize; ask for the current one.
        let geometry = conn
            .get_geometry(root)
            .map_err(|e| fail(format!("GetGeometry: {e}")))?
            .reply()
            .map_err(|e| fail(format!("GetGeometry: {e}")))?;
        let (sw, sh) = (i64::from(geometry.width), i64::from(geometry.height));
        let inside = rect.x >= 0
            && rect.y >= 0
            && i64::from(rect.x) + i64::from(rect.width) <= sw
            && i64::from(rect.y) + i64::from(rect.height) <= sh;
        if !inside {
            return Err(fail(format!(
                "rect {rect} lies outside the {sw}x{sh} screen (it must fit within 0..{sw} x \
                 0..{sh})"
            )));
        }
        Ok(Self {
            conn,
            root,
            display: display_name,
            rect,
            channels,
            layout,
            clock,
            exposure_us: CameraSettings::default().exposure_us,
            delivered: 0,
            queue: VecDeque::new(),
            max_reply_bytes: MAX_REPLY_BYTES,
        })
    }

    /// The grabbed rectangle.
    pub fn rect(&self) -> ScreenRect {
        self.rect
    }

    fn fail(&self, reason: String) -> DeviceError {
        DeviceError::Failed {
            device: format!("screen camera on X display {}", self.display),
            reason,
        }
    }

    /// One grab of the rectangle, as f32 DN.
    fn grab(&self) -> Result<Image, DeviceError> {
        let width = self.rect.width as usize;
        let height = self.rect.height as usize;
        let stride = self.layout.stride(width);
        let rows_per_strip = (self.max_reply_bytes / stride.max(1)).clamp(1, height);
        let mut data = Vec::with_capacity(width * height * self.channels);
        let mut row0 = 0usize;
        while row0 < height {
            let rows = rows_per_strip.min(height - row0);
            // Fits: open() checked the rect against a screen of at most 32767 pixels a side.
            let (x, y) = (self.rect.x as i16, (self.rect.y as usize + row0) as i16);
            let what = || format!("GetImage of {} (rows {row0}..{})", self.rect, row0 + rows);
            let cookie = self
                .conn
                .get_image(
                    ImageFormat::Z_PIXMAP,
                    self.root,
                    x,
                    y,
                    width as u16,
                    rows as u16,
                    u32::MAX,
                )
                .map_err(|e| self.fail(format!("{}: {e}", what())))?;
            let reply = cookie
                .reply()
                .map_err(|e| self.fail(format!("{}: {e}", what())))?;
            if reply.depth != self.layout.depth {
                return Err(self.fail(format!(
                    "GetImage returned depth {}, the root depth is {}",
                    reply.depth, self.layout.depth
                )));
            }
            decode_rows(
                &reply.data,
                width,
                rows,
                &self.layout,
                self.channels,
                &mut data,
            )
            .map_err(|e| self.fail(e))?;
            row0 += rows;
        }
        Image::from_vec(width, height, self.channels, data).map_err(|e| self.fail(e.to_string()))
    }
}

impl Camera for ScreenCamera {
    fn info(&self) -> CameraInfo {
        CameraInfo {
            name: format!("X11 screen grab of {} on {}", self.rect, self.display),
            width: self.rect.width as usize,
            height: self.rect.height as usize,
            channels: self.channels,
            bit_depth: 8,
        }
    }

    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError> {
        if !settings.exposure_us.is_finite() || settings.exposure_us <= 0.0 {
            return Err(self.fail(format!(
                "exposure_us must be positive, got {}",
                crate::num::Num(settings.exposure_us)
            )));
        }
        if settings.gain_db != 0.0 {
            return Err(self.fail(format!(
                "gain_db = {}: a screen grab has no gain; set 0",
                settings.gain_db
            )));
        }
        // Nominal: a grab is instantaneous, the value is only recorded in each frame.
        self.exposure_us = settings.exposure_us;
        Ok(AcceptedCameraSettings::new(self.exposure_us, 0.0))
    }

    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError> {
        match mode {
            TriggerMode::Software => Ok(()),
            _ => Err(super::unsupported_mode(
                "the screen camera",
                mode,
                "a grab is taken when triggered; use kind = \"software\"",
            )),
        }
    }

    fn software_trigger(&mut self) -> Result<(), DeviceError> {
        let exposure_start_ns = self.clock.now_ns();
        let image = self.grab()?;
        self.delivered += 1;
        self.queue.push_back(Frame {
            sequence: self.delivered,
            exposure_start_ns,
            exposure_us: self.exposure_us,
            timestamp: TimestampKind::StartOfExposure,
            image,
        });
        Ok(())
    }

    fn receive(&mut self, _timeout_ns: u64) -> Result<Frame, DeviceError> {
        // Every trigger queues its frame before it returns, so with none queued none will come:
        // waiting out the timeout would only slow the loop down.
        self.queue.pop_front().ok_or_else(|| DeviceError::Timeout {
            device: format!("screen camera on X display {}", self.display),
            what: "a frame (none queued: no trigger since the last frame)".into(),
            waited_ms: 0.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::clock::VirtualClock;
    use crate::rig::xserver::{start_or_skip, XServer};
    use x11rb::connection::RequestConnection;
    use x11rb::protocol::randr::ConnectionExt as _;
    use x11rb::protocol::xproto::{CreateGCAux, CreateWindowAux, WindowClass};
    use x11rb::wrapper::ConnectionExt as _;

    const BGRX_LSB: PixelLayout = PixelLayout {
        depth: 24,
        bytes_per_pixel: 4,
        scanline_pad_bits: 32,
        msb_first: false,
        shifts: [16, 8, 0],
    };

    /// Encodes (r, g, b) pixels the way `layout` says, rows padded to the stride.
    fn encode(layout: &PixelLayout, width: usize, pixels: &[[u8; 3]]) -> Vec<u8> {
        let stride = layout.stride(width);
        let bpp = layout.bytes_per_pixel;
        let mut out = Vec::new();
        for row in pixels.chunks(width) {
            let start = out.len();
            for p in row {
                let v = (0..3).fold(0u32, |acc, c| acc | u32::from(p[c]) << layout.shifts[c]);
                for i in 0..bpp {
                    let shift = if layout.msb_first { bpp - 1 - i } else { i };
                    out.push((v >> (8 * shift)) as u8);
                }
            }
            out.resize(start + stride, 0xAA);
        }
        out
    }

    /// The test pattern: an 8-px checkerboard whose cells cycle through `LEVELS`.
    const LEVELS: [u8; 7] = [0, 10, 37, 128, 255, 1, 254];
    fn level_at(x: usize, y: usize) -> u8 {
        LEVELS[(x / 8 + 3 * (y / 8)) % LEVELS.len()]
    }

    #[test]
    fn decodes_every_handled_layout() {
        let rgb = [[1, 2, 3], [200, 100, 50], [7, 7, 7]];
        for layout in [
            BGRX_LSB,
            PixelLayout {
                msb_first: true,
                ..BGRX_LSB
            },
            PixelLayout {
                bytes_per_pixel: 3,
                ..BGRX_LSB
            },
            PixelLayout {
                bytes_per_pixel: 3,
                msb_first: true,
                shifts: [0, 8, 16],
                ..BGRX_LSB
            },
            PixelLayout {
                shifts: [24, 16, 8],
                ..BGRX_LSB
            },
        ] {
            let data = encode(&layout, 3, &rgb);
            let mut out = Vec::new();
            decode_rows(&data, 3, 1, &layout, 3, &mut out).unwrap();
            assert_eq!(out, [1., 2., 3., 200., 100., 50., 7., 7., 7.], "{layout:?}");
            let mut grey = Vec::new();
            decode_rows(&data, 3, 1, &layout, 1, &mut grey).unwrap();
            let luma = 0.2126 * 200.0 + 0.7152 * 100.0 + 0.0722 * 50.0;
            assert_eq!(grey[2], 7.0);
            assert!((grey[1] - luma).abs() < 1e-4, "{grey:?}");
        }
    }

    #[test]
    fn honours_scanline_padding_and_short_replies() {
        // 24 bpp, 5 px = 15 bytes a row, padded to 16 at a 32-bit pad.
        let layout = PixelLayout {
            bytes_per_pixel: 3,
            ..BGRX_LSB
        };
        assert_eq!(layout.stride(5), 16);
        let pixels: Vec<[u8; 3]> = (0..10u8).map(|i| [i; 3]).collect();
        let data = encode(&layout, 5, &pixels);
        assert_eq!(data.len(), 32);
        let mut out = Vec::new();
        decode_rows(&data, 5, 2, &layout, 1, &mut out).unwrap();
        assert_eq!(out, (0..10u8).map(f32::from).collect::<Vec<_>>());
        let err = decode_rows(&data[..31], 5, 2, &layout, 1, &mut out).unwrap_err();
        assert!(err.contains("31 bytes"), "{err}");
    }

    #[test]
    fn only_eight_bit_masks_are_accepted() {
        assert_eq!(mask_shift(0xff0000), Some(16));
        assert_eq!(mask_shift(0xff), Some(0));
        assert_eq!(mask_shift(0x3ff00000), None); // depth 30
        assert_eq!(mask_shift(0xf800), None); // 565
        assert_eq!(mask_shift(0), None);
    }

    #[test]
    fn rect_displays_as_x_geometry() {
        let r = ScreenRect {
            x: 1280,
            y: -3,
            width: 800,
            height: 600,
        };
        assert_eq!(r.to_string(), "800x600+1280-3");
    }

    /// A window at `rect` showing the checkerboard, drawn with PutImage in the root format.
    fn show_pattern(conn: &RustConnection, screen: usize, rect: ScreenRect) -> Window {
        let layout = pixel_layout(conn.setup(), screen).unwrap();
        let s = &conn.setup().roots[screen];
        let win = conn.generate_id().unwrap();
        conn.create_window(
            s.root_depth,
            win,
            s.root,
            rect.x as i16,
            rect.y as i16,
            rect.width as u16,
            rect.height as u16,
            0,
            WindowClass::INPUT_OUTPUT,
            s.root_visual,
            // No window manager here; override-redirect keeps any from moving it.
            &CreateWindowAux::new()
                .override_redirect(1)
                .background_pixel(s.black_pixel),
        )
        .unwrap();
        conn.map_window(win).unwrap();
        let gc = conn.generate_id().unwrap();
        conn.create_gc(gc, win, &CreateGCAux::new()).unwrap();
        conn.sync().unwrap();
        let (w, h) = (rect.width as usize, rect.height as usize);
        let pixels: Vec<[u8; 3]> = (0..w * h).map(|i| [level_at(i % w, i / w); 3]).collect();
        let data = encode(&layout, w, &pixels);
        let stride = layout.stride(w);
        // PutImage is bound by the maximum request length: send strips of rows.
        let rows_per_request = ((conn.maximum_request_bytes() - 64) / stride).clamp(1, h);
        for (k, chunk) in data.chunks(rows_per_request * stride).enumerate() {
            let rows = chunk.len() / stride;
            conn.put_image(
                ImageFormat::Z_PIXMAP,
                win,
                gc,
                w as u16,
                rows as u16,
                0,
                (k * rows_per_request) as i16,
                0,
                s.root_depth,
                chunk,
            )
            .unwrap();
        }
        conn.sync().unwrap();
        win
    }

    fn assert_is_pattern(image: &Image, channels: usize) {
        assert_eq!(image.channels(), channels);
        let mut wrong = 0usize;
        for y in 0..image.height() {
            for x in 0..image.width() {
                for c in 0..channels {
                    if image.get(x, y, c) != Some(f32::from(level_at(x, y))) {
                        wrong += 1;
                    }
                }
            }
        }
        assert_eq!(wrong, 0, "{wrong} samples differ from the pattern");
    }

    fn virtual_clock() -> (Arc<VirtualClock>, Arc<dyn Clock>) {
        let c = Arc::new(VirtualClock::new());
        (c.clone(), c)
    }

    #[test]
    fn grabs_a_window_pattern_exactly_in_one_request_and_in_strips() {
        let Some(x) = start_or_skip(XServer::xvfb(1920, 1080)).unwrap() else {
            return;
        };
        let (conn, screen) = x11rb::connect(Some(x.display())).unwrap();
        let rect = ScreenRect {
            x: 37,
            y: 21,
            width: 1000,
            height: 700,
        };
        let _win = show_pattern(&conn, screen, rect);
        let (vclock, clock) = virtual_clock();
        for channels in [1, 3] {
            let mut cam =
                ScreenCamera::open(Some(x.display()), rect, channels, clock.clone()).unwrap();
            assert_eq!(cam.info().width, 1000);
            assert_eq!(cam.info().height, 700);
            assert_eq!(cam.info().bit_depth, 8);
            vclock.advance_to(5_000);
            cam.software_trigger().unwrap();
            let f = cam.receive(0).unwrap();
            assert_eq!(f.exposure_start_ns, 5_000);
            assert_is_pattern(&f.image, channels);
            // Strips of 3 rows (and a short last one): the same pixels.
            cam.max_reply_bytes = 3 * cam.layout.stride(1000) + 1;
            cam.software_trigger().unwrap();
            let g = cam.receive(0).unwrap();
            assert_eq!(g.image, f.image);
        }
        // The full 1920x1080 screen in one reply (8 MB at 32 bpp).
        let full = ScreenRect {
            x: 0,
            y: 0,
            width: 1920,
            height: 1080,
        };
        let mut cam = ScreenCamera::open(Some(x.display()), full, 1, clock).unwrap();
        assert!(cam.layout.stride(1920) * 1080 <= cam.max_reply_bytes);
        cam.software_trigger().unwrap();
        let f = cam.receive(0).unwrap();
        assert_eq!(f.image.get(37, 21, 0), Some(f32::from(level_at(0, 0))));
        assert_eq!(
            f.image.get(37 + 999, 21 + 699, 0),
            Some(f32::from(level_at(999, 699)))
        );
        assert_eq!(f.image.get(37 + 8, 21, 0), Some(f32::from(level_at(8, 0))));
    }

    #[test]
    fn counts_triggers_and_frames_and_times_out_when_empty() {
        let Some(x) = start_or_skip(XServer::xvfb(64, 48)).unwrap() else {
            return;
        };
        let (vclock, clock) = virtual_clock();
        let rect = ScreenRect {
            x: 8,
            y: 8,
            width: 16,
            height: 8,
        };
        let mut cam = ScreenCamera::open(Some(x.display()), rect, 1, clock).unwrap();
        let accepted = cam
            .configure(&CameraSettings {
                exposure_us: 1234.5,
                gain_db: 0.0,
            })
            .unwrap();
        assert_eq!(accepted.exposure_us, 1234.5);
        for k in 0..3 {
            vclock.advance_to(100 * (k + 1));
            cam.software_trigger().unwrap();
        }
        for k in 0..3u64 {
            let f = cam.receive(1_000_000).unwrap();
            assert_eq!(f.sequence, k + 1);
            assert_eq!(f.exposure_start_ns, 100 * (k + 1));
            assert_eq!(f.exposure_us, 1234.5);
            assert_eq!(f.image.shape(), (16, 8, 1));
        }
        assert!(matches!(
            cam.receive(1_000_000),
            Err(DeviceError::Timeout { .. })
        ));
        cam.software_trigger().unwrap();
        assert_eq!(cam.receive(0).unwrap().sequence, 4);
        let err = cam
            .configure(&CameraSettings {
                exposure_us: 1000.0,
                gain_db: 6.0,
            })
            .unwrap_err();
        assert!(err.to_string().contains("gain_db = 6"), "{err}");
        assert!(cam
            .configure(&CameraSettings {
                exposure_us: -1.0,
                gain_db: 0.0,
            })
            .is_err());
    }

    #[test]
    fn refuses_rects_off_the_screen_and_bad_channel_counts() {
        let Some(x) = start_or_skip(XServer::xvfb(640, 480)).unwrap() else {
            return;
        };
        let clock: Arc<dyn Clock> = Arc::new(VirtualClock::new());
        for rect in [
            ScreenRect {
                x: 600,
                y: 0,
                width: 100,
                height: 100,
            },
            ScreenRect {
                x: -1,
                y: 0,
                width: 10,
                height: 10,
            },
            ScreenRect {
                x: 0,
                y: 400,
                width: 640,
                height: 81,
            },
        ] {
            let err = ScreenCamera::open(Some(x.display()), rect, 1, clock.clone())
                .err()
                .unwrap()
                .to_string();
            assert!(err.contains(&rect.to_string()), "{err}");
            assert!(err.contains("640x480"), "{err}");
        }
        let whole = ScreenRect {
            x: 0,
            y: 0,
            width: 640,
            height: 480,
        };
        assert!(ScreenCamera::open(Some(x.display()), whole, 1, clock.clone()).is_ok());
        let err = ScreenCamera::open(Some(x.display()), whole, 2, clock)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("channels = 2"), "{err}");
    }

    /// The two-monitor server the window tests use: RandR shows two enabled CRTCs, each driving
    /// one output, at distinct positions (what winit 0.30 enumerates as monitors), and a window
    /// on the second monitor grabs exactly.
    #[test]
    fn dummy_xorg_has_two_randr_monitors_and_grabs_on_the_second() {
        let Some(x) = start_or_skip(XServer::dummy_xorg(&[(1280, 720), (800, 600)])).unwrap()
        else {
            return;
        };
        let (conn, screen) = x11rb::connect(Some(x.display())).unwrap();
        let root = conn.setup().roots[screen].root;
        let res = conn
            .randr_get_screen_resources_current(root)
            .unwrap()
            .reply()
            .unwrap();
        let primary = conn
            .randr_get_output_primary(root)
            .unwrap()
            .reply()
            .unwrap()
            .output;
        // winit 0.30.13 (x11/monitor.rs, query_monitor_list): one monitor per CRTC with a
        // non-zero size and at least one output; name, modes and primary from its first output;
        // refresh rate from the CRTC's mode.
        let mut monitors = Vec::new();
        for &crtc in &res.crtcs {
            let info = conn
                .randr_get_crtc_info(crtc, res.config_timestamp)
                .unwrap()
                .reply()
                .unwrap();
            if info.width == 0 || info.height == 0 || info.outputs.is_empty() {
                continue;
            }
            let output = conn
                .randr_get_output_info(info.outputs[0], res.config_timestamp)
                .unwrap()
                .reply()
                .unwrap();
            let mode = res.modes.iter().find(|m| m.id == info.mode).unwrap();
            let refresh_hz =
                f64::from(mode.dot_clock) / (f64::from(mode.htotal) * f64::from(mode.vtotal));
            assert!((refresh_hz - 60.0).abs() < 0.01, "{refresh_hz} Hz");
            monitors.push((
                String::from_utf8_lossy(&output.name).into_owned(),
                info.x,
                info.y,
                info.width,
                info.height,
                info.outputs[0] == primary,
            ));
        }
        monitors.sort_by_key(|m| m.1);
        assert_eq!(
            monitors,
            [
                ("DUMMY0".to_string(), 0, 0, 1280, 720, true),
                ("DUMMY1".to_string(), 1280, 0, 800, 600, false)
            ]
        );
        let rect = ScreenRect {
            x: 1280,
            y: 0,
            width: 800,
            height: 600,
        };
        let _win = show_pattern(&conn, screen, rect);
        let clock: Arc<dyn Clock> = Arc::new(VirtualClock::new());
        let mut cam = ScreenCamera::open(Some(x.display()), rect, 1, clock).unwrap();
        cam.software_trigger().unwrap();
        assert_is_pattern(&cam.receive(0).unwrap().image, 1);
    }
}
