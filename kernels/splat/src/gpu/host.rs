//! Host side of the WGSL rasterizer: device set-up, buffers, dispatches and read-back.

use std::sync::{Arc, Mutex};

use bytemuck::{Pod, Zeroable};

use crate::types::{
    GaussianGrads, Gaussians, OutputGrads, RenderCamera, RenderOptions, RenderOutput,
};

const COMMON: &str = include_str!("../../../../shaders/splat_common.wgsl");
const SRC_PROJECT: &str = include_str!("../../../../shaders/splat_project.wgsl");
const SRC_SCAN: &str = include_str!("../../../../shaders/splat_scan.wgsl");
const SRC_EMIT: &str = include_str!("../../../../shaders/splat_emit.wgsl");
const SRC_RADIX: &str = include_str!("../../../../shaders/splat_radix.wgsl");
const SRC_RANGES: &str = include_str!("../../../../shaders/splat_ranges.wgsl");
const SRC_RASTER: &str = include_str!("../../../../shaders/splat_raster.wgsl");
const SRC_NORMALS: &str = include_str!("../../../../shaders/splat_normals.wgsl");
const SRC_RASTER_BWD: &str = include_str!("../../../../shaders/splat_raster_bwd.wgsl");
const SRC_PROJECT_BWD: &str = include_str!("../../../../shaders/splat_project_bwd.wgsl");
const SRC_POSE_REDUCE: &str = include_str!("../../../../shaders/splat_pose_reduce.wgsl");

/// Tile edge in pixels; must equal `TILE` in `shaders/splat_common.wgsl`.
pub const TILE: u32 = 16;
/// Per (tile, Gaussian) partial-gradient width; must equal `NPART` in the shaders.
const NPART: u64 = 12;
/// Threads per workgroup of the 1D kernels.
const WG: u32 = 256;
/// Elements per workgroup of the block scan.
const BLOCK: u32 = 512;

/// Errors of the WGSL rasterizer.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No usable adapter (no Vulkan/GL driver; install `mesa-vulkan-drivers` for lavapipe).
    #[error(
        "no GPU adapter found ({0}); install mesa-vulkan-drivers (lavapipe) or set WGPU_BACKEND"
    )]
    NoAdapter(String),
    /// The adapter refused to create a device.
    #[error("could not create a wgpu device: {0}")]
    Device(String),
    /// The inputs are inconsistent (lengths, camera).
    #[error("invalid input to the WGSL rasterizer: {0}")]
    Input(String),
    /// The scene needs a buffer larger than the device allows.
    #[error("scene too large for the device: {0}")]
    TooLarge(String),
    /// A wgpu validation or out-of-memory error, or a failed map/poll.
    #[error("wgpu error: {0}")]
    Wgpu(String),
}

/// Options of [`Context::with_options`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ContextOptions {
    /// Fill every new buffer with 0xFF bytes (NaN as f32, `u32::MAX` as u32) so that kernels that
    /// rely on zeroed memory fail. On by default in this crate's tests.
    pub garbage_fill: bool,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CameraU {
    size: [u32; 4],
    intr: [f32; 4],
    r0: [f32; 4],
    r1: [f32; 4],
    r2: [f32; 4],
    t: [f32; 4],
    lim: [f32; 4],
    counts: [u32; 4],
    opts: [f32; 4],
    bg: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params4 {
    a: u32,
    b: u32,
    c: u32,
    d: u32,
}

struct Pipelines {
    project: wgpu::ComputePipeline,
    scan_blocks: wgpu::ComputePipeline,
    add_offsets: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    radix_count: wgpu::ComputePipeline,
    radix_scatter: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
    raster: wgpu::ComputePipeline,
    normals: wgpu::ComputePipeline,
    raster_bwd: wgpu::ComputePipeline,
    project_bwd: wgpu::ComputePipeline,
    pose_reduce: wgpu::ComputePipeline,
}

/// A wgpu device with the compiled splatting kernels.
pub struct Context {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter_name: String,
    limits: wgpu::Limits,
    pipes: Pipelines,
    garbage_fill: bool,
    errors: Arc<Mutex<Vec<String>>>,
}

/// The result of a forward pass: the images (read back) and the device buffers the backward
/// pass needs.
pub struct Forward {
    /// Colour, depth, alpha and normals.
    pub output: RenderOutput,
    /// Number of (tile, Gaussian) intersections that were sorted.
    pub n_intersections: u32,
    camera: RenderCamera,
    n_gauss: u32,
    cam_buf: wgpu::Buffer,
    gauss_buf: wgpu::Buffer,
    proj: wgpu::Buffer,
    counts: wgpu::Buffer,
    offsets: wgpu::Buffer,
    vals: wgpu::Buffer,
    slot_gauss: wgpu::Buffer,
    ranges: wgpu::Buffer,
    depth: wgpu::Buffer,
    alpha: wgpu::Buffer,
    tfinal: wgpu::Buffer,
    last: wgpu::Buffer,
}

/// Rejects options the kernels cannot honour (non-finite or out-of-range values) with a clear
/// error; every finite in-range value is passed to the kernels.
fn check_options(o: &RenderOptions) -> Result<(), GpuError> {
    let ok = o.near.is_finite()
        && o.alpha_max > 0.0
        && o.alpha_max < 1.0
        && o.alpha_min > 0.0
        && o.alpha_min <= o.alpha_max
        && o.transmittance_min >= 0.0
        && o.transmittance_min < 1.0
        && o.fov_clamp > 0.0
        && o.fov_clamp.is_finite()
        && o.dilation_px2 >= 0.0
        && o.dilation_px2.is_finite()
        && o.background.iter().all(|v| v.is_finite());
    if ok {
        Ok(())
    } else {
        Err(GpuError::Input(format!(
            "RenderOptions out of range (need finite near, 0 < alpha_min <= alpha_max < 1, 0 <= transmittance_min < 1, fov_clamp > 0, finite dilation_px2 >= 0, finite background): {o:?}"
        )))
    }
}

/// Workgroup counts (x, y) for `groups` workgroups, split over y beyond the 65535 limit.
fn grid(groups: u32) -> (u32, u32) {
    if groups <= 65535 {
        (groups.max(1), 1)
    } else {
        (65535, groups.div_ceil(65535))
    }
}

impl Context {
    /// Opens the first adapter of `WGPU_BACKEND` (default: all native backends) and compiles the
    /// kernels. Garbage fill is on in this crate's unit tests and when `HISLAM_GPU_GARBAGE=1`.
    pub fn new() -> Result<Self, GpuError> {
        let garbage = cfg!(test) || std::env::var("HISLAM_GPU_GARBAGE").is_ok_and(|v| v == "1");
        Self::with_options(ContextOptions {
            garbage_fill: garbage,
        })
    }

    /// [`Context::new`] with explicit options.
    pub fn with_options(opts: ContextOptions) -> Result<Self, GpuError> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let adapter_name = format!("{} ({:?})", info.name, info.backend);
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("hislam-splat"),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device(e.to_string()))?;
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let make = |src: &str, entry: &str| -> wgpu::ComputePipeline {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(entry),
                source: wgpu::ShaderSource::Wgsl(format!("{COMMON}\n{src}").into()),
            });
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let pipes = Pipelines {
            project: make(SRC_PROJECT, "main"),
            scan_blocks: make(SRC_SCAN, "scan_blocks"),
            add_offsets: make(SRC_SCAN, "add_offsets"),
            emit: make(SRC_EMIT, "emit"),
            radix_count: make(SRC_RADIX, "radix_count"),
            radix_scatter: make(SRC_RADIX, "radix_scatter"),
            ranges: make(SRC_RANGES, "main"),
            raster: make(SRC_RASTER, "main"),
            normals: make(SRC_NORMALS, "main"),
            raster_bwd: make(SRC_RASTER_BWD, "main"),
            project_bwd: make(SRC_PROJECT_BWD, "main"),
            pose_reduce: make(SRC_POSE_REDUCE, "main"),
        };
        let ctx = Self {
            device,
            queue,
            adapter_name,
            limits,
            pipes,
            garbage_fill: opts.garbage_fill,
            errors,
        };
        ctx.check_errors("compiling the splatting kernels")?;
        Ok(ctx)
    }

    /// Name and backend of the adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)`.
    pub fn adapter_name(&self) -> &str {
        &self.adapter_name
    }

    fn check_errors(&self, what: &str) -> Result<(), GpuError> {
        let mut v = self
            .errors
            .lock()
            .map_err(|_| GpuError::Wgpu("error sink poisoned".into()))?;
        if v.is_empty() {
            Ok(())
        } else {
            let msg = format!("{what}: {}", v.join("; "));
            v.clear();
            Err(GpuError::Wgpu(msg))
        }
    }

    fn buffer(
        &self,
        label: &str,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer, GpuError> {
        let size = bytes.max(64).next_multiple_of(16);
        if size > self.limits.max_buffer_size || size > self.limits.max_storage_buffer_binding_size
        {
            return Err(GpuError::TooLarge(format!(
                "buffer `{label}` needs {size} bytes, the device allows {} (binding {})",
                self.limits.max_buffer_size, self.limits.max_storage_buffer_binding_size
            )));
        }
        let usage = usage | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC;
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        });
        if self.garbage_fill {
            self.queue
                .write_buffer(&buf, 0, &vec![0xFFu8; size as usize]);
        }
        Ok(buf)
    }

    fn storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        self.buffer(label, bytes, wgpu::BufferUsages::STORAGE)
    }

    fn upload<T: Pod>(
        &self,
        label: &str,
        data: &[T],
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer, GpuError> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.buffer(label, bytes.len() as u64, usage)?;
        if !bytes.is_empty() {
            self.queue.write_buffer(&buf, 0, bytes);
        }
        Ok(buf)
    }

    fn bind(&self, pipe: &wgpu::ComputePipeline, bufs: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = bufs
            .iter()
            .map(|(b, buf)| wgpu::BindGroupEntry {
                binding: *b,
                resource: buf.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipe.get_bind_group_layout(0),
            entries: &entries,
        })
    }

    fn dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipe: &wgpu::ComputePipeline,
        bg: &wgpu::BindGroup,
        groups: (u32, u32),
    ) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
        pass.set_pipeline(pipe);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(groups.0, groups.1, 1);
    }

    fn read_back<T: Pod>(&self, src: &wgpu::Buffer, count: usize) -> Result<Vec<T>, GpuError> {
        let bytes = (count * std::mem::size_of::<T>()) as u64;
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let size = bytes.next_multiple_of(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("staging"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(src, 0, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Wgpu(format!("poll: {e}")))?;
        rx.recv()
            .map_err(|e| GpuError::Wgpu(format!("map callback: {e}")))?
            .map_err(|e| GpuError::Wgpu(format!("map: {e}")))?;
        let out = {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| GpuError::Wgpu(format!("mapped range: {e}")))?;
            let all: &[u8] = &view;
            bytemuck::pod_collect_to_vec::<u8, T>(&all[..bytes as usize])
        };
        staging.unmap();
        self.check_errors("reading back")?;
        Ok(out)
    }

    fn camera_uniform(
        cam: &RenderCamera,
        opts: &RenderOptions,
        n_gauss: u32,
        n_isect: u32,
    ) -> CameraU {
        let r = cam.rot_cw;
        CameraU {
            size: [
                cam.width,
                cam.height,
                cam.width.div_ceil(TILE),
                cam.height.div_ceil(TILE),
            ],
            intr: [cam.fx, cam.fy, cam.cx, cam.cy],
            r0: [r[0][0], r[0][1], r[0][2], 0.0],
            r1: [r[1][0], r[1][1], r[1][2], 0.0],
            r2: [r[2][0], r[2][1], r[2][2], 0.0],
            t: [cam.t_cw[0], cam.t_cw[1], cam.t_cw[2], 0.0],
            lim: [
                opts.fov_clamp * cam.width as f32 / (2.0 * cam.fx),
                opts.fov_clamp * cam.height as f32 / (2.0 * cam.fy),
                opts.dilation_px2,
                0.0,
            ],
            counts: [n_gauss, n_isect, 0, 0],
            opts: [
                opts.near,
                opts.alpha_max,
                opts.alpha_min,
                opts.transmittance_min,
            ],
            bg: [
                opts.background[0],
                opts.background[1],
                opts.background[2],
                0.0,
            ],
        }
    }

    /// Exclusive prefix sum of `n` u32 in `data`, in place. Returns the buffer holding the total
    /// at index 0 (the last level's block sum).
    fn scan(
        &self,
        enc: &mut wgpu::CommandEncoder,
        data: &wgpu::Buffer,
        n: u32,
    ) -> Result<wgpu::Buffer, GpuError> {
        let blocks = n.div_ceil(BLOCK).max(1);
        let params = self.upload(
            "scan params",
            &[Params4 {
                a: n,
                b: 0,
                c: 0,
                d: 0,
            }],
            wgpu::BufferUsages::UNIFORM,
        )?;
        let sums = self.storage("scan sums", u64::from(blocks) * 4)?;
        let bg = self.bind(
            &self.pipes.scan_blocks,
            &[(0, &params), (1, data), (2, &sums)],
        );
        self.dispatch(enc, &self.pipes.scan_blocks, &bg, grid(blocks));
        if blocks == 1 {
            return Ok(sums);
        }
        let total = self.scan(enc, &sums, blocks)?;
        let bg = self.bind(
            &self.pipes.add_offsets,
            &[(0, &params), (1, data), (2, &sums)],
        );
        self.dispatch(enc, &self.pipes.add_offsets, &bg, grid(n.div_ceil(WG)));
        Ok(total)
    }

    /// Renders `gaussians` from `cam` with the rasterizer constants `opts` (near plane, alpha
    /// clamp and minimum, transmittance cut-off, EWA field-of-view clamp, background; passed to
    /// the kernels as uniforms): colour, RaDe-GS depth, alpha and normals, as
    /// [`crate::cpu::forward`] does.
    pub fn render(
        &self,
        gaussians: &Gaussians,
        cam: &RenderCamera,
        opts: &RenderOptions,
    ) -> Result<Forward, GpuError> {
        check_options(opts)?;
        let n = gaussians.len();
        if gaussians.rotations.len() != n
            || gaussians.log_scales.len() != n
            || gaussians.opacity_logits.len() != n
            || gaussians.colors.len() != n
        {
            return Err(GpuError::Input(format!(
                "Gaussians arrays differ in length: means {n}, rotations {}, log_scales {}, opacity_logits {}, colors {}",
                gaussians.rotations.len(),
                gaussians.log_scales.len(),
                gaussians.opacity_logits.len(),
                gaussians.colors.len()
            )));
        }
        let intr_ok = [cam.fx, cam.fy, cam.cx, cam.cy]
            .iter()
            .all(|v| v.is_finite())
            && cam.fx > 0.0
            && cam.fy > 0.0
            && cam
                .rot_cw
                .iter()
                .flatten()
                .chain(cam.t_cw.iter())
                .all(|v| v.is_finite());
        if cam.width == 0 || cam.height == 0 || !intr_ok {
            return Err(GpuError::Input(format!(
                "camera must have a non-empty image, positive finite focal lengths and a finite pose: {cam:?}"
            )));
        }
        let n_gauss = u32::try_from(n).map_err(|_| GpuError::TooLarge(format!("{n} Gaussians")))?;
        let packed: Vec<[f32; 16]> = (0..n)
            .map(|i| {
                let m = gaussians.means[i];
                let q = gaussians.rotations[i];
                let s = gaussians.log_scales[i];
                let c = gaussians.colors[i];
                [
                    m[0],
                    m[1],
                    m[2],
                    gaussians.opacity_logits[i],
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    s[0],
                    s[1],
                    s[2],
                    0.0,
                    c[0],
                    c[1],
                    c[2],
                    0.0,
                ]
            })
            .collect();
        let (w, h) = (cam.width, cam.height);
        let (gx, gy) = (w.div_ceil(TILE), h.div_ceil(TILE));
        let npix = u64::from(w) * u64::from(h);
        let ng = u64::from(n_gauss);

        let cam_buf = self.upload(
            "camera",
            &[Self::camera_uniform(cam, opts, n_gauss, 0)],
            wgpu::BufferUsages::UNIFORM,
        )?;
        let gauss_buf = self.upload("gaussians", &packed, wgpu::BufferUsages::STORAGE)?;
        let proj = self.storage("proj", ng * 64)?;
        let rects = self.storage("rects", ng * 16)?;
        let counts = self.storage("counts", ng * 4)?;
        let offsets = self.storage("offsets", ng * 4)?;

        // Project, then scan a copy of the counts into offsets.
        let mut enc = self.device.create_command_encoder(&Default::default());
        let bg = self.bind(
            &self.pipes.project,
            &[
                (0, &cam_buf),
                (1, &gauss_buf),
                (2, &proj),
                (3, &rects),
                (4, &counts),
            ],
        );
        self.dispatch(
            &mut enc,
            &self.pipes.project,
            &bg,
            grid(n_gauss.div_ceil(WG)),
        );
        let mut n_isect = 0u32;
        if n_gauss > 0 {
            enc.copy_buffer_to_buffer(&counts, 0, &offsets, 0, ng * 4);
            let total = self.scan(&mut enc, &offsets, n_gauss)?;
            self.queue.submit([enc.finish()]);
            let t: Vec<u32> = self.read_back(&total, 1)?;
            n_isect = t[0];
        } else {
            self.queue.submit([enc.finish()]);
        }
        self.queue.write_buffer(
            &cam_buf,
            0,
            bytemuck::bytes_of(&Self::camera_uniform(cam, opts, n_gauss, n_isect)),
        );

        let np = u64::from(n_isect);
        let keys = self.storage("keys", np * 8)?;
        let vals = self.storage("vals", np * 4)?;
        let slot_gauss = self.storage("slot_gauss", u64::from(n_isect) * 4)?;
        let ranges = self.storage("ranges", u64::from(gx * gy) * 8)?;
        let color = self.storage("color", npix * 12)?;
        let depth = self.storage("depth", npix * 4)?;
        let alpha = self.storage("alpha", npix * 4)?;
        let tfinal = self.storage("tfinal", npix * 4)?;
        let last = self.storage("last", npix * 4)?;
        let normal = self.storage("normal", npix * 12)?;

        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&ranges, 0, None);
        let mut keep = Vec::new();
        if n_isect > 0 {
            let bg = self.bind(
                &self.pipes.emit,
                &[
                    (0, &cam_buf),
                    (1, &proj),
                    (2, &rects),
                    (3, &offsets),
                    (4, &keys),
                    (5, &vals),
                    (6, &slot_gauss),
                ],
            );
            self.dispatch(&mut enc, &self.pipes.emit, &bg, grid(n_gauss.div_ceil(WG)));
            keep.push(self.radix_sort(&mut enc, &keys, &vals, n_isect, gx * gy)?);
            let bg = self.bind(
                &self.pipes.ranges,
                &[(0, &cam_buf), (1, &keys), (2, &ranges)],
            );
            self.dispatch(
                &mut enc,
                &self.pipes.ranges,
                &bg,
                grid(n_isect.div_ceil(WG)),
            );
        }
        let bg = self.bind(
            &self.pipes.raster,
            &[
                (0, &cam_buf),
                (1, &proj),
                (2, &vals),
                (3, &slot_gauss),
                (4, &ranges),
                (5, &color),
                (6, &depth),
                (7, &alpha),
                (8, &tfinal),
                (9, &last),
            ],
        );
        self.dispatch(&mut enc, &self.pipes.raster, &bg, (gx, gy));
        let bg = self.bind(
            &self.pipes.normals,
            &[(0, &cam_buf), (1, &depth), (2, &normal)],
        );
        self.dispatch(&mut enc, &self.pipes.normals, &bg, (gx, gy));
        self.queue.submit([enc.finish()]);
        drop(keep);

        let p = npix as usize;
        let output = RenderOutput {
            width: w,
            height: h,
            color: self.read_back(&color, 3 * p)?,
            depth: self.read_back(&depth, p)?,
            alpha: self.read_back(&alpha, p)?,
            normal: self.read_back(&normal, 3 * p)?,
        };
        self.check_errors("forward pass")?;
        Ok(Forward {
            output,
            n_intersections: n_isect,
            camera: *cam,
            n_gauss,
            cam_buf,
            gauss_buf,
            proj,
            counts,
            offsets,
            vals,
            slot_gauss,
            ranges,
            depth,
            alpha,
            tfinal,
            last,
        })
    }

    /// Stable LSD radix sort of the first `n` (tile, depth bits) keys in `keys` (tile ids below
    /// `n_tiles`) with their payloads `vals`, ascending, 8 bits per pass: four passes over the
    /// depth bits, then as many over the tile id as its bytes need (`splat_radix.wgsl`). The
    /// result is in `keys` / `vals`. Returns the buffers the recorded passes use.
    fn radix_sort(
        &self,
        enc: &mut wgpu::CommandEncoder,
        keys: &wgpu::Buffer,
        vals: &wgpu::Buffer,
        n: u32,
        n_tiles: u32,
    ) -> Result<Vec<wgpu::Buffer>, GpuError> {
        let mut keep = Vec::new();
        let n_blocks = n.div_ceil(256).max(1);
        let keys2 = self.storage("radix keys", u64::from(n) * 8)?;
        let vals2 = self.storage("radix vals", u64::from(n) * 4)?;
        let hist = self.storage("radix histograms", u64::from(n_blocks) * 256 * 4)?;
        let tile_bytes = (32 - n_tiles.saturating_sub(1).leading_zeros())
            .div_ceil(8)
            .max(1);
        let passes: Vec<(u32, u32)> = (0..4)
            .map(|b| (1, 8 * b))
            .chain((0..tile_bytes).map(|b| (0, 8 * b)))
            .collect();
        for (pi, &(word, shift)) in passes.iter().enumerate() {
            let (src_k, src_v, dst_k, dst_v) = if pi % 2 == 0 {
                (keys, vals, &keys2, &vals2)
            } else {
                (&keys2, &vals2, keys, vals)
            };
            let pb = self.upload(
                "radix params",
                &[Params4 {
                    a: n,
                    b: word,
                    c: shift,
                    d: n_blocks,
                }],
                wgpu::BufferUsages::UNIFORM,
            )?;
            let bg = self.bind(&self.pipes.radix_count, &[(0, &pb), (1, src_k), (3, &hist)]);
            self.dispatch(enc, &self.pipes.radix_count, &bg, grid(n_blocks));
            keep.push(self.scan(enc, &hist, n_blocks * 256)?);
            let bg = self.bind(
                &self.pipes.radix_scatter,
                &[
                    (0, &pb),
                    (1, src_k),
                    (2, src_v),
                    (3, &hist),
                    (4, dst_k),
                    (5, dst_v),
                ],
            );
            self.dispatch(enc, &self.pipes.radix_scatter, &bg, grid(n_blocks));
            keep.push(pb);
        }
        if passes.len() % 2 == 1 {
            enc.copy_buffer_to_buffer(&keys2, 0, keys, 0, u64::from(n) * 8);
            enc.copy_buffer_to_buffer(&vals2, 0, vals, 0, u64::from(n) * 4);
        }
        keep.extend([keys2, vals2, hist]);
        Ok(keep)
    }

    /// Seconds one device-side copy of `bytes` bytes takes (median of 5): the memory-bandwidth
    /// baseline the benchmark prints next to the kernels. Uses the wall clock (benchmarks only).
    pub fn copy_bandwidth_probe(&self, bytes: u64) -> Result<f64, GpuError> {
        let a = self.storage("probe a", bytes)?;
        let b = self.storage("probe b", bytes)?;
        let size = a.size();
        let mut times = Vec::new();
        for _ in 0..5 {
            let t0 = std::time::Instant::now();
            let mut enc = self.device.create_command_encoder(&Default::default());
            enc.copy_buffer_to_buffer(&a, 0, &b, 0, size);
            self.queue.submit([enc.finish()]);
            self.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| GpuError::Wgpu(format!("poll: {e}")))?;
            times.push(t0.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        self.check_errors("bandwidth probe")?;
        Ok(times[2])
    }

    /// Per Gaussian of `fwd`: true when it touches at least one tile (a non-zero tile count),
    /// as [`crate::cpu::Projected::visible`] on the CPU. Reads back one u32 per Gaussian.
    pub fn visible(&self, fwd: &Forward) -> Result<Vec<bool>, GpuError> {
        let counts: Vec<u32> = self.read_back(&fwd.counts, fwd.n_gauss as usize)?;
        Ok(counts.into_iter().map(|c| c > 0).collect())
    }

    /// The sorted tile lists of `fwd`, as [`crate::cpu::forward::bin_tiles`] returns them:
    /// Gaussian indices grouped by tile, each group in depth order, and per tile `[start, end)`.
    /// Reads back one u32 per intersection (tests and diagnostics).
    pub fn tile_lists(&self, fwd: &Forward) -> Result<(Vec<u32>, Vec<[u32; 2]>), GpuError> {
        let n = fwd.n_intersections as usize;
        let (tx, ty) = crate::cpu::tile_grid(fwd.camera.width, fwd.camera.height);
        let ranges: Vec<[u32; 2]> = self.read_back(&fwd.ranges, (tx * ty) as usize)?;
        if n == 0 {
            return Ok((Vec::new(), ranges));
        }
        let vals: Vec<u32> = self.read_back(&fwd.vals, n)?;
        let slot_gauss: Vec<u32> = self.read_back(&fwd.slot_gauss, n)?;
        let list = vals
            .iter()
            .map(|&v| slot_gauss.get(v as usize).copied().unwrap_or(u32::MAX))
            .collect();
        Ok((list, ranges))
    }

    /// Gradients of a loss with respect to the Gaussians of `fwd` and the camera pose, given the
    /// loss gradients with respect to its colour, depth, alpha and normal images (crate-level
    /// [`OutputGrads`]; an empty vector means no gradient through that output). The normal
    /// gradient is chained into a depth gradient on the CPU with
    /// [`crate::cpu::normals_from_depth_backward`] (an O(pixels) pass). Returns the crate-level
    /// [`GaussianGrads`] (incl. `mean2d_norm` and `pose`), as [`crate::cpu::backward`] does.
    /// Bit-identical across runs.
    pub fn backward(&self, fwd: &Forward, grads: &OutputGrads) -> Result<GaussianGrads, GpuError> {
        let (w, h) = (fwd.camera.width, fwd.camera.height);
        let p = (w as usize) * (h as usize);
        let check = |name: &str, v: &[f32], want: usize| -> Result<(), GpuError> {
            if !v.is_empty() && v.len() != want {
                return Err(GpuError::Input(format!(
                    "OutputGrads.{name} for a {w}x{h} image needs {want} values (or none), got {}",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(GpuError::Input(format!(
                    "OutputGrads.{name}[{i}] is not finite ({})",
                    v[i]
                )));
            }
            Ok(())
        };
        check("color", &grads.color, 3 * p)?;
        check("depth", &grads.depth, p)?;
        check("alpha", &grads.alpha, p)?;
        check("normal", &grads.normal, 3 * p)?;
        let mut g_depth = if grads.depth.is_empty() {
            vec![0.0f32; p]
        } else {
            grads.depth.clone()
        };
        if !grads.normal.is_empty() {
            crate::cpu::normals_from_depth_backward(
                &fwd.output.depth,
                &fwd.camera,
                &grads.normal,
                &mut g_depth,
            );
        }
        let zeros3 = vec![0.0f32; 3 * p];
        let g_color: &[f32] = if grads.color.is_empty() {
            &zeros3
        } else {
            &grads.color
        };
        let zeros1 = vec![0.0f32; p];
        let g_alpha: &[f32] = if grads.alpha.is_empty() {
            &zeros1
        } else {
            &grads.alpha
        };
        let gcd: Vec<[f32; 4]> = (0..p)
            .map(|i| {
                [
                    g_color[3 * i],
                    g_color[3 * i + 1],
                    g_color[3 * i + 2],
                    g_depth[i],
                ]
            })
            .collect();
        let gcd_buf = self.upload("grad colour depth", &gcd, wgpu::BufferUsages::STORAGE)?;
        let ga_buf = self.upload("grad alpha", g_alpha, wgpu::BufferUsages::STORAGE)?;
        let ni = u64::from(fwd.n_intersections);
        let part: Vec<wgpu::Buffer> = (0..NPART / 4)
            .map(|k| self.storage(&format!("partials {k}"), ni * 16))
            .collect::<Result<_, _>>()?;
        let out = self.storage("gaussian grads", u64::from(fwd.n_gauss) * 64)?;
        let pose_parts = self.storage("pose parts", u64::from(fwd.n_gauss) * 32)?;
        let pose_out = self.storage("pose grad", 32)?;
        let (gx, gy) = (w.div_ceil(TILE), h.div_ceil(TILE));
        let mut enc = self.device.create_command_encoder(&Default::default());
        if ni > 0 {
            let bg = self.bind(
                &self.pipes.raster_bwd,
                &[
                    (0, &fwd.cam_buf),
                    (1, &fwd.proj),
                    (2, &fwd.vals),
                    (3, &fwd.slot_gauss),
                    (4, &fwd.ranges),
                    (5, &fwd.depth),
                    (6, &fwd.alpha),
                    (7, &fwd.tfinal),
                    (8, &fwd.last),
                    (9, &gcd_buf),
                    (10, &ga_buf),
                    (11, &part[0]),
                    (12, &part[1]),
                    (13, &part[2]),
                ],
            );
            self.dispatch(&mut enc, &self.pipes.raster_bwd, &bg, (gx, gy));
        }
        let bg = self.bind(
            &self.pipes.project_bwd,
            &[
                (0, &fwd.cam_buf),
                (1, &fwd.gauss_buf),
                (2, &fwd.counts),
                (3, &fwd.offsets),
                (4, &part[0]),
                (7, &part[1]),
                (8, &part[2]),
                (5, &out),
                (6, &pose_parts),
            ],
        );
        self.dispatch(
            &mut enc,
            &self.pipes.project_bwd,
            &bg,
            grid(fwd.n_gauss.div_ceil(WG)),
        );
        let bg = self.bind(
            &self.pipes.pose_reduce,
            &[(0, &fwd.cam_buf), (1, &pose_parts), (2, &pose_out)],
        );
        self.dispatch(&mut enc, &self.pipes.pose_reduce, &bg, (1, 1));
        self.queue.submit([enc.finish()]);
        let raw: Vec<[f32; 16]> = self.read_back(&out, fwd.n_gauss as usize)?;
        let pr: Vec<f32> = self.read_back(&pose_out, 8)?;
        self.check_errors("backward pass")?;
        Ok(GaussianGrads {
            means: raw.iter().map(|r| [r[0], r[1], r[2]]).collect(),
            opacity_logits: raw.iter().map(|r| r[3]).collect(),
            rotations: raw.iter().map(|r| [r[4], r[5], r[6], r[7]]).collect(),
            log_scales: raw.iter().map(|r| [r[8], r[9], r[10]]).collect(),
            colors: raw.iter().map(|r| [r[12], r[13], r[14]]).collect(),
            mean2d_norm: raw.iter().map(|r| r[11].hypot(r[15])).collect(),
            pose: [pr[0], pr[1], pr[2], pr[4], pr[5], pr[6]],
        })
    }
}
