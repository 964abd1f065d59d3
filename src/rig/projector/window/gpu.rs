//! The wgpu side of the projector window: one surface, one pipeline, one texture per pattern.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use wgpu::util::DeviceExt;

use super::{resolve_placement, GpuBackend, Placement, RenderStats};
use crate::rig::{DeviceError, PatternRaster};

const DEVICE: &str = "projector window";

fn failed(reason: impl Into<String>) -> DeviceError {
    DeviceError::Failed {
        device: DEVICE.into(),
        reason: reason.into(),
    }
}

/// The surface format to render into: an 8-bit UNORM format if offered (so the surface stores
/// drive values as they are), else an sRGB one only with `allow_srgb`. Returns the format and
/// whether it is sRGB.
pub fn choose_surface_format(
    offered: &[wgpu::TextureFormat],
    allow_srgb: bool,
) -> Result<(wgpu::TextureFormat, bool), String> {
    use wgpu::TextureFormat as F;
    // 8 bits a channel only: a 10-bit target would requantise the 8-bit drive values.
    for preferred in [F::Bgra8Unorm, F::Rgba8Unorm] {
        if offered.contains(&preferred) {
            return Ok((preferred, false));
        }
    }
    let srgb = offered
        .iter()
        .copied()
        .find(|f| matches!(f, F::Bgra8UnormSrgb | F::Rgba8UnormSrgb));
    match srgb {
        Some(f) if allow_srgb => Ok((f, true)),
        Some(_) => Err(format!(
            "the surface offers only sRGB 8-bit formats ({offered:?}); an sRGB surface \
             re-encodes every drive value (10 becomes 56), so patterns would not be exact. \
             Set rig.window.allow_srgb = true to run anyway (with a matching gamma \
             calibration), or use another backend (rig.window.backend)"
        )),
        None => Err(format!(
            "the surface offers no 8-bit RGBA/BGRA format (offered: {offered:?})"
        )),
    }
}

fn backends(choice: GpuBackend) -> wgpu::Backends {
    match choice {
        GpuBackend::Auto => (wgpu::Backends::VULKAN | wgpu::Backends::GL).with_env(),
        GpuBackend::Vulkan => wgpu::Backends::VULKAN,
        GpuBackend::Gl => wgpu::Backends::GL,
    }
}

struct GpuPattern {
    // Kept alive for the bind group; never written again after upload.
    _texture: wgpu::Texture,
    _placement: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

/// What the renderer is running on, for logs and the manifest.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GpuInfo {
    pub adapter: String,
    pub backend: String,
    pub driver: String,
    pub surface_format: String,
    pub present_mode: String,
    pub srgb: bool,
}

/// The renderer of one window.
pub struct Gpu {
    _instance: wgpu::Instance,
    device: wgpu::Device,
    queue: wgpu::Queue,
    surface: wgpu::Surface<'static>,
    config: wgpu::SurfaceConfiguration,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    patterns: Vec<GpuPattern>,
    stats: RenderStats,
    info: GpuInfo,
    errors: Arc<Mutex<Vec<String>>>,
}

impl Gpu {
    /// Creates the surface on `target` and everything needed to draw patterns on it.
    pub fn new(
        display: Box<dyn wgpu::wgt::WgpuHasDisplayHandle>,
        target: impl Into<wgpu::SurfaceTarget<'static>>,
        size: (u32, u32),
        backend: GpuBackend,
        allow_srgb: bool,
    ) -> Result<Self, DeviceError> {
        let mut desc = wgpu::InstanceDescriptor::new_with_display_handle(display);
        desc.backends = backends(backend);
        let instance = wgpu::Instance::new(desc);
        let surface = instance
            .create_surface(target)
            .map_err(|e| failed(format!("cannot create a {backend:?} surface: {e}")))?;
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: Some(&surface),
            ..Default::default()
        }))
        .map_err(|e| {
            failed(format!(
                "no graphics adapter can present to this window with backend {backend:?}: {e} \
                 (for a software GPU install mesa-vulkan-drivers, or set rig.window.backend = \"gl\")"
            ))
        })?;
        let ainfo = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("skinrig projector"),
            required_limits:
                wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| failed(format!("cannot open device on {}: {e}", ainfo.name)))?;
        // Validation errors must become device errors, not panics.
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            tracing::error!("wgpu: {e}");
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));

        let caps = surface.get_capabilities(&adapter);
        let (format, srgb) = choose_surface_format(&caps.formats, allow_srgb).map_err(failed)?;
        if srgb {
            tracing::warn!(
                ?format,
                "projector surface is sRGB (allowed by rig.window.allow_srgb): drive values \
                 are re-encoded by the sRGB transfer function"
            );
        }
        let present_mode = if caps.present_modes.contains(&wgpu::PresentMode::Fifo) {
            wgpu::PresentMode::Fifo
        } else {
            *caps
                .present_modes
                .first()
                .ok_or_else(|| failed("the surface offers no present mode"))?
        };
        let alpha_mode = if caps.alpha_modes.contains(&wgpu::CompositeAlphaMode::Opaque) {
            wgpu::CompositeAlphaMode::Opaque
        } else {
            wgpu::CompositeAlphaMode::Auto
        };
        let mut config = surface
            .get_default_config(&adapter, size.0.max(1), size.1.max(1))
            .ok_or_else(|| failed("the surface is not supported by the adapter"))?;
        config.format = format;
        config.present_mode = present_mode;
        config.alpha_mode = alpha_mode;
        // One frame in flight: a show returns when its frame is the one being presented.
        config.desired_maximum_frame_latency = 1;
        surface.configure(&device, &config);

        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("pattern shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("pattern"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("pattern"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("pattern"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let info = GpuInfo {
            adapter: ainfo.name.clone(),
            backend: format!("{:?}", ainfo.backend),
            driver: format!("{} {}", ainfo.driver, ainfo.driver_info)
                .trim()
                .to_string(),
            surface_format: format!("{format:?}"),
            present_mode: format!("{present_mode:?}"),
            srgb,
        };
        tracing::info!(?info, "projector renderer ready");
        let gpu = Self {
            _instance: instance,
            device,
            queue,
            surface,
            config,
            pipeline,
            layout,
            patterns: Vec::new(),
            stats: RenderStats::default(),
            info,
            errors,
        };
        gpu.take_errors("creating the renderer")?;
        Ok(gpu)
    }

    pub fn info(&self) -> &GpuInfo {
        &self.info
    }

    pub fn stats(&self) -> RenderStats {
        self.stats
    }

    /// The surface size now.
    pub fn size(&self) -> (u32, u32) {
        (self.config.width, self.config.height)
    }

    fn take_errors(&self, doing: &str) -> Result<(), DeviceError> {
        let mut v = self
            .errors
            .lock()
            .map_err(|_| failed("error log poisoned"))?;
        if v.is_empty() {
            Ok(())
        } else {
            let all = v.join("; ");
            v.clear();
            Err(failed(format!("graphics error while {doing}: {all}")))
        }
    }

    /// Reconfigures the surface after the window changed size.
    pub fn resize(&mut self, width: u32, height: u32) {
        if width == 0 || height == 0 || (width, height) == self.size() {
            return;
        }
        self.config.width = width;
        self.config.height = height;
        self.surface.configure(&self.device, &self.config);
    }

    /// Replaces the pattern list: one texture each, written once here and never again.
    pub fn upload(
        &mut self,
        rasters: &[PatternRaster],
        monitor: (u32, u32),
        placement: Placement,
        offset_px: [u32; 2],
    ) -> Result<(), DeviceError> {
        let max = self.device.limits().max_texture_dimension_2d;
        let mut patterns = Vec::with_capacity(rasters.len());
        for (i, r) in rasters.iter().enumerate() {
            let what = |reason: String| failed(format!("pattern {i} ('{}'): {reason}", r.name));
            let (x, y) = resolve_placement((r.width, r.height), monitor, placement, offset_px)
                .map_err(what)?;
            if r.data.len() != r.width as usize * r.height as usize {
                return Err(what(format!(
                    "{} bytes for {}x{} pixels",
                    r.data.len(),
                    r.width,
                    r.height
                )));
            }
            if r.width > max || r.height > max {
                return Err(what(format!(
                    "larger than the GPU's {max} px texture limit"
                )));
            }
            let size = wgpu::Extent3d {
                width: r.width,
                height: r.height,
                depth_or_array_layers: 1,
            };
            let texture = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(&r.name),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::R8Unorm,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            self.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                &r.data,
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(r.width),
                    rows_per_image: Some(r.height),
                },
                size,
            );
            self.stats.texture_uploads += 1;
            self.stats.uploaded_bytes += r.data.len() as u64;
            let words: [i32; 4] = [x as i32, y as i32, r.width as i32, r.height as i32];
            let mut bytes = [0u8; 16];
            for (chunk, w) in bytes.chunks_exact_mut(4).zip(words) {
                chunk.copy_from_slice(&w.to_ne_bytes());
            }
            let placement_buf = self
                .device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("placement"),
                    contents: &bytes,
                    usage: wgpu::BufferUsages::UNIFORM,
                });
            let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
            let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(&r.name),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::TextureView(&view),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: placement_buf.as_entire_binding(),
                    },
                ],
            });
            patterns.push(GpuPattern {
                _texture: texture,
                _placement: placement_buf,
                bind,
            });
        }
        // The uploads must have landed before the first show is timed.
        self.queue.submit(std::iter::empty());
        self.wait_idle()?;
        self.take_errors("uploading patterns")?;
        self.patterns = patterns;
        Ok(())
    }

    fn wait_idle(&self) -> Result<(), DeviceError> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: Some(Duration::from_secs(10)),
            })
            .map(|_| ())
            .map_err(|e| failed(format!("waiting for the GPU: {e}")))
    }

    fn acquire(&mut self) -> Result<wgpu::SurfaceTexture, DeviceError> {
        for _ in 0..3 {
            match self.surface.get_current_texture() {
                wgpu::CurrentSurfaceTexture::Success(t) => return Ok(t),
                wgpu::CurrentSurfaceTexture::Suboptimal(t) => return Ok(t),
                wgpu::CurrentSurfaceTexture::Outdated | wgpu::CurrentSurfaceTexture::Lost => {
                    self.surface.configure(&self.device, &self.config);
                }
                wgpu::CurrentSurfaceTexture::Timeout | wgpu::CurrentSurfaceTexture::Occluded => {}
                wgpu::CurrentSurfaceTexture::Validation => {
                    self.take_errors("acquiring a frame")?;
                    return Err(failed("validation error acquiring a frame"));
                }
            }
        }
        Err(failed(
            "the surface gave no frame after 3 tries (window hidden or lost?)",
        ))
    }

    /// Draws pattern `index` (`None`: black), presents it and waits until the GPU has finished
    /// the frame. One render pass, one draw: nothing is uploaded or copied.
    pub fn draw(&mut self, index: Option<usize>) -> Result<(), DeviceError> {
        if let Some(i) = index {
            if i >= self.patterns.len() {
                return Err(DeviceError::NoSuchPattern {
                    device: DEVICE.into(),
                    index: i,
                    count: self.patterns.len(),
                });
            }
        }
        let frame = self.acquire()?;
        let view = frame
            .texture
            .create_view(&wgpu::TextureViewDescriptor::default());
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("show"),
            });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("show"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: None,
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(p) = index.and_then(|i| self.patterns.get(i)) {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &p.bind, &[]);
                pass.draw(0..3, 0..1);
            }
        }
        self.queue.submit(Some(encoder.finish()));
        self.queue.present(frame);
        self.wait_idle()?;
        self.take_errors("presenting")?;
        self.stats.draws += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::TextureFormat as F;

    #[test]
    fn prefers_unorm_and_refuses_srgb_only() {
        assert_eq!(
            choose_surface_format(&[F::Bgra8UnormSrgb, F::Bgra8Unorm], false),
            Ok((F::Bgra8Unorm, false))
        );
        assert_eq!(
            choose_surface_format(&[F::Rgba8UnormSrgb, F::Rgba8Unorm], false),
            Ok((F::Rgba8Unorm, false))
        );
        // A 10-bit format would requantise the 8-bit values: skipped for the 8-bit one.
        assert_eq!(
            choose_surface_format(&[F::Rgb10a2Unorm, F::Bgra8Unorm], false),
            Ok((F::Bgra8Unorm, false))
        );
        let e = choose_surface_format(&[F::Bgra8UnormSrgb], false).unwrap_err();
        assert!(e.contains("allow_srgb"), "{e}");
        assert_eq!(
            choose_surface_format(&[F::Bgra8UnormSrgb], true),
            Ok((F::Bgra8UnormSrgb, true))
        );
        assert!(choose_surface_format(&[F::Rgba16Float], true).is_err());
    }
}
