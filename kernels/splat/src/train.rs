//! Fitting Gaussians to posed views: one optimisation step per call ([`Trainer::step`]), plus
//! [`fit_map`], the library entry of `hislam fit-map` (known poses + 3DGS).

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::adam::{Adam, AdamConfig};
use crate::cpu::{Par, backward_with, forward_with};
use crate::error::{Result, SplatError, check_len};
use crate::init::{InitOptions, init_from_rgbd};
use crate::loss;
use crate::types::{
    GaussianGrads, Gaussians, OutputGrads, RenderCamera, RenderOptions, RenderOutput,
};

/// One posed training view.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Debug, PartialEq)]
pub struct TrainView {
    /// Intrinsics, image size and world-to-camera pose.
    pub camera: RenderCamera,
    /// Target colour, interleaved linear RGB in [0, 1], `3 * width * height`.
    pub rgb: Vec<f32>,
    /// Depth supervision (z-depth, world units, 0 = invalid), `width * height`, if any.
    pub depth: Option<Vec<f32>>,
    /// Normal prior (camera frame, xyz interleaved), if any.
    pub normal_prior: Option<Vec<f32>>,
}

impl TrainView {
    pub(crate) fn check(&self, i: usize) -> Result<()> {
        let n = (self.camera.width * self.camera.height) as usize;
        check_len("TrainView.rgb", 3 * n, self.rgb.len())
            .and_then(|_| {
                self.depth
                    .as_ref()
                    .map_or(Ok(()), |d| check_len("TrainView.depth", n, d.len()))
            })
            .and_then(|_| {
                self.normal_prior.as_ref().map_or(Ok(()), |d| {
                    check_len("TrainView.normal_prior", 3 * n, d.len())
                })
            })
            .map_err(|e| SplatError::Invalid(format!("view {i}: {e}")))
    }
}

/// Loss weights and optimiser settings. `Default` is the reference online-mapping loss (spec
/// 10.7) without the normal term (no prior) and with the scale regulariser.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainConfig {
    pub adam: AdamConfig,
    pub render: RenderOptions,
    /// Weight of the masked L1 colour term (reference 0.95).
    pub lambda_color: f32,
    /// Weight of `1 - SSIM` (reference 0 online, 0.2 in refinement).
    pub lambda_ssim: f32,
    /// Weight of the inverse-depth L1 (reference 0.25).
    pub lambda_depth: f32,
    /// Weight of the normal cosine loss (reference 0.01 online on Replica).
    pub lambda_normal: f32,
    /// Weight of the scale regulariser (reference 10).
    pub lambda_scale: f32,
    /// GT pixels with channel sum <= this are masked out of the colour L1 (reference 0.01).
    pub rgb_mask_threshold: f32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            adam: AdamConfig::default(),
            render: RenderOptions::default(),
            lambda_color: 0.95,
            lambda_ssim: 0.0,
            lambda_depth: 0.25,
            lambda_normal: 0.01,
            lambda_scale: 10.0,
            rgb_mask_threshold: 0.01,
        }
    }
}

/// Figures of one training step (measured on the render before the update).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepStats {
    /// Total loss.
    pub loss: f64,
    /// PSNR of the rendered colour against the view, dB.
    pub psnr: f64,
    /// Mean |rendered - target| depth over valid pixels, world units (if the view has depth).
    pub depth_l1: Option<f64>,
    /// Gaussians touching at least one tile.
    pub visible: usize,
}

/// The image losses of one render: total value, image gradients, depth L1 figure.
struct StepLosses {
    total: f64,
    grads: OutputGrads,
    depth_l1: Option<f64>,
}

/// Optimises Gaussians against a fixed set of posed views.
#[derive(Clone, Debug)]
pub struct Trainer {
    pub gaussians: Gaussians,
    pub adam: Adam,
    pub views: Vec<TrainView>,
    pub config: TrainConfig,
    /// Steps taken.
    pub iteration: u64,
    /// Densification statistics: accumulated `|dL/dmean2d|` and visibility counts.
    pub grad2d_sum: Vec<f32>,
    pub grad2d_count: Vec<u32>,
    /// How the CPU kernels split their work (serial by default; results do not depend on it).
    pub par: Par,
}

impl Trainer {
    /// A trainer over `views`, starting from `gaussians` with zero Adam moments.
    pub fn new(gaussians: Gaussians, views: Vec<TrainView>, config: TrainConfig) -> Result<Self> {
        for (i, v) in views.iter().enumerate() {
            v.check(i)?;
        }
        let n = gaussians.len();
        Ok(Self {
            adam: Adam::new(config.adam, n),
            gaussians,
            views,
            config,
            iteration: 0,
            grad2d_sum: vec![0.0; n],
            grad2d_count: vec![0; n],
            par: Par::SERIAL,
        })
    }

    /// One step on view `view_index`: render, losses, backward, Adam (all on the CPU).
    pub fn step(&mut self, view_index: usize) -> Result<StepStats> {
        let view = self.view(view_index)?;
        let cam = view.camera;
        let (out, state) = forward_with(&self.gaussians, &cam, &self.config.render, self.par)?;
        let l = self.losses(view_index, &out)?;
        let g = backward_with(
            &self.gaussians,
            &cam,
            &self.config.render,
            &state,
            &l.grads,
            self.par,
        )?;
        let visible: Vec<bool> = state.projected.iter().map(|p| p.visible()).collect();
        self.finish(view_index, &out, l, g, &visible)
    }

    /// [`Trainer::step`] with the forward and backward rasterizer passes on the WGSL kernels of
    /// `ctx` (the gradients come back from the device); losses, their image gradients, the
    /// scale regulariser and Adam stay on the CPU. Deterministic like the CPU step; its result
    /// tracks the CPU step within the kernels' f32 rounding (see `tests/gpu_vs_cpu.rs`).
    #[cfg(feature = "gpu")]
    pub fn step_gpu(&mut self, ctx: &crate::gpu::Context, view_index: usize) -> Result<StepStats> {
        let cam = self.view(view_index)?.camera;
        let gpu_err = |e: crate::gpu::GpuError| SplatError::Gpu(e.to_string());
        let fwd = ctx
            .render(&self.gaussians, &cam, &self.config.render)
            .map_err(gpu_err)?;
        let l = self.losses(view_index, &fwd.output)?;
        let g = ctx.backward(&fwd, &l.grads).map_err(gpu_err)?;
        let visible = ctx.visible(&fwd).map_err(gpu_err)?;
        let out = fwd.output;
        self.finish(view_index, &out, l, g, &visible)
    }

    fn view(&self, view_index: usize) -> Result<&TrainView> {
        self.views.get(view_index).ok_or_else(|| {
            SplatError::Invalid(format!("view {view_index} of {}", self.views.len()))
        })
    }

    /// The image losses of a render of view `view_index` and their gradients.
    fn losses(&self, view_index: usize, out: &RenderOutput) -> Result<StepLosses> {
        let view = self.view(view_index)?;
        let c = &self.config;
        let cam = view.camera;
        let l1 = loss::l1_color(&out.color, &view.rgb, c.rgb_mask_threshold, c.lambda_color)?;
        let mut total = l1.value;
        let mut d_color = l1.grad;
        if c.lambda_ssim > 0.0 {
            let (s, g) = loss::ssim(
                &out.color,
                &view.rgb,
                cam.width as usize,
                cam.height as usize,
            )?;
            total += c.lambda_ssim as f64 * (1.0 - s);
            for (d, gv) in d_color.iter_mut().zip(g) {
                *d -= c.lambda_ssim * gv;
            }
        }
        let mut grads = OutputGrads {
            color: d_color,
            ..OutputGrads::default()
        };
        let mut depth_l1 = None;
        if let Some(target) = &view.depth {
            if c.lambda_depth > 0.0 {
                let l = loss::inverse_depth_l1(&out.depth, target, 0.01, c.lambda_depth)?;
                total += l.value;
                grads.depth = l.grad;
            }
            depth_l1 = Some(loss::depth_l1(&out.depth, target, 0.01));
        }
        if let (Some(prior), true) = (&view.normal_prior, c.lambda_normal > 0.0) {
            let l = loss::normal_cosine(&out.normal, prior, c.lambda_normal)?;
            total += l.value;
            grads.normal = l.grad;
        }
        Ok(StepLosses {
            total,
            grads,
            depth_l1,
        })
    }

    /// Scale regulariser, densification statistics and the Adam update of one step.
    fn finish(
        &mut self,
        view_index: usize,
        out: &RenderOutput,
        l: StepLosses,
        mut g: GaussianGrads,
        visible: &[bool],
    ) -> Result<StepStats> {
        let c = &self.config;
        let mut total = l.total;
        if c.lambda_scale > 0.0 {
            let (v, gs) = loss::scale_regularizer(&self.gaussians.log_scales, c.lambda_scale);
            total += v;
            for (a, b) in g.log_scales.iter_mut().zip(gs) {
                for k in 0..3 {
                    a[k] += b[k];
                }
            }
        }
        check_len("visibility mask", self.gaussians.len(), visible.len())?;
        let mut n_visible = 0;
        for (i, &v) in visible.iter().enumerate() {
            if v {
                n_visible += 1;
                self.grad2d_sum[i] += g.mean2d_norm[i];
                self.grad2d_count[i] += 1;
            }
        }
        self.adam.step(&mut self.gaussians, &g)?;
        self.iteration += 1;
        let psnr = loss::psnr(&out.color, &self.view(view_index)?.rgb);
        Ok(StepStats {
            loss: total,
            psnr,
            depth_l1: l.depth_l1,
            visible: n_visible,
        })
    }

    /// Removes Gaussians with opacity below `min_opacity` (and their optimiser state); returns
    /// how many were removed.
    pub fn prune(&mut self, min_opacity: f32) -> usize {
        let keep: Vec<bool> = self
            .gaussians
            .opacity_logits
            .iter()
            .map(|l| 1.0 / (1.0 + (-l).exp()) >= min_opacity)
            .collect();
        self.retain(&keep)
    }

    /// 3DGS densification (spec 10.8): Gaussians whose mean accumulated `|dL/dmean2d|` is at
    /// least `cfg.grad_threshold` are cloned (max scale `<= cfg.clone_max_scale`) or split in two
    /// (new means drawn from the Gaussian itself, scales / 1.6, the original removed); then
    /// Gaussians with opacity `< cfg.min_opacity` or max scale `> cfg.max_scale` are pruned.
    /// New Gaussians get zero Adam moments; the statistics are reset. Returns (added, removed).
    pub fn densify<R: Rng + ?Sized>(&mut self, cfg: &DensifyConfig, rng: &mut R) -> (usize, usize) {
        let n = self.gaussians.len();
        let (added, split) = clone_and_split(
            &mut self.gaussians,
            &self.grad2d_sum,
            &self.grad2d_count,
            cfg,
            rng,
        );
        let g = &self.gaussians;
        self.adam.push(added);
        self.grad2d_sum = vec![0.0; g.len()];
        self.grad2d_count = vec![0; g.len()];
        let keep = prune_mask(g, n, &split, cfg, |_| PruneRule::Normal);
        let removed = self.retain(&keep);
        (added, removed)
    }

    /// Keeps the Gaussians with `keep[i]` (and their optimiser state and statistics); returns how
    /// many were removed.
    pub fn retain(&mut self, keep: &[bool]) -> usize {
        let removed = keep.iter().filter(|k| !**k).count();
        if removed == 0 {
            return 0;
        }
        self.gaussians.retain(keep);
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut it = keep.iter();
            v.retain(|_| it.next().copied().unwrap_or(true));
        }
        filt(&mut self.grad2d_sum, keep);
        filt(&mut self.grad2d_count, keep);
        self.adam.retain(keep);
        removed
    }

    /// Renders every view and averages PSNR, SSIM and depth L1 (over views with depth).
    pub fn evaluate(&self) -> Result<FitMetrics> {
        let (mut p, mut pr, mut s, mut d, mut nd) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for v in &self.views {
            let (out, _) = forward_with(&self.gaussians, &v.camera, &self.config.render, self.par)?;
            p += loss::psnr(&out.color, &v.rgb);
            pr += loss::psnr_reference(&out.color, &v.rgb);
            s += loss::ssim(
                &out.color,
                &v.rgb,
                v.camera.width as usize,
                v.camera.height as usize,
            )?
            .0;
            if let Some(t) = &v.depth {
                d += loss::depth_l1(&out.depth, t, 0.01);
                nd += 1;
            }
        }
        let n = self.views.len().max(1) as f64;
        Ok(FitMetrics {
            psnr: p / n,
            psnr_reference: pr / n,
            ssim: s / n,
            depth_l1_m: (nd > 0).then(|| d / nd as f64),
            iterations: self.iteration,
            gaussians: self.gaussians.len(),
        })
    }
}

/// Thresholds of [`Trainer::densify`]. `Default` is the reference (spec 10.8, extent 6).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DensifyConfig {
    /// Mean `|dL/dmean2d|` (pixels) above which a Gaussian is densified (reference 2e-4).
    pub grad_threshold: f32,
    /// Clone when the largest scale is at most this, split otherwise (reference 0.01 * 6).
    pub clone_max_scale: f32,
    /// Prune below this opacity (reference 0.005 at initialisation, 0.7 online).
    pub min_opacity: f32,
    /// Prune above this largest scale (reference 0.1 * 6).
    pub max_scale: f32,
}

impl Default for DensifyConfig {
    fn default() -> Self {
        Self {
            grad_threshold: 2e-4,
            clone_max_scale: 0.06,
            min_opacity: 0.005,
            max_scale: 0.6,
        }
    }
}

/// Which Gaussians survive the prune half of densification (spec 10.8): not a split original
/// (index `< n` with `split[i]`), opacity at least `cfg.min_opacity` unless `spared(i)`, largest
/// scale at most `cfg.max_scale`, and not `extra_prune(i)` (e.g. too large on screen). The
/// caller spares what its schedule spares (the online map: the newest keyframe's Gaussians).
pub fn prune_mask(
    g: &Gaussians,
    n: usize,
    split: &[bool],
    cfg: &DensifyConfig,
    rule: impl Fn(usize) -> PruneRule,
) -> Vec<bool> {
    (0..g.len())
        .map(|i| {
            let o = 1.0 / (1.0 + (-g.opacity_logits[i]).exp());
            let ls = g.log_scales[i];
            let smax = ls[0].max(ls[1]).max(ls[2]).exp();
            let r = rule(i);
            !(i < n && split.get(i).copied().unwrap_or(false))
                && (o >= cfg.min_opacity || r == PruneRule::SpareOpacity)
                && r != PruneRule::Prune
                && smax <= cfg.max_scale
        })
        .collect()
}

/// A caller's rule for one Gaussian in [`prune_mask`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PruneRule {
    /// The usual tests.
    Normal,
    /// Exempt from the opacity test.
    SpareOpacity,
    /// Pruned whatever the tests say.
    Prune,
}

/// The clone/split half of 3DGS densification (spec 10.8): every Gaussian whose mean
/// accumulated `|dL/dmean2d|` (`grad_sum / count`, pixels) is at least `cfg.grad_threshold` is
/// cloned (max scale `<= cfg.clone_max_scale`) or split in two (means drawn from the Gaussian,
/// scales / 1.6); copies are appended and inherit the anchor. Returns how many were appended and,
/// per original Gaussian, whether it was split (the caller removes those).
pub fn clone_and_split<R: Rng + ?Sized>(
    g: &mut Gaussians,
    grad_sum: &[f32],
    count: &[u32],
    cfg: &DensifyConfig,
    rng: &mut R,
) -> (usize, Vec<bool>) {
    let n = g.len();
    let mut split = vec![false; n];
    let mut added = 0;
    for i in 0..n.min(grad_sum.len()).min(count.len()) {
        let cnt = count[i];
        if cnt == 0 || grad_sum[i] / (cnt as f32) < cfg.grad_threshold {
            continue;
        }
        let ls = g.log_scales[i];
        let smax = ls[0].max(ls[1]).max(ls[2]).exp();
        if !smax.is_finite() {
            continue;
        }
        if smax <= cfg.clone_max_scale {
            push_copy(g, i, g.means[i], ls);
            added += 1;
        } else {
            split[i] = true;
            let (q, _) = crate::cpu::math::quat_normalize(g.rotations[i]);
            let r = crate::cpu::math::quat_to_rot(q);
            let s = ls.map(f32::exp);
            let new_ls = ls.map(|v| v - 1.6f32.ln());
            for _ in 0..2 {
                let z: [f32; 3] = std::array::from_fn(|k| s[k] * std_normal(rng));
                let d = crate::cpu::math::mv(&r, z);
                let m = g.means[i];
                push_copy(g, i, [m[0] + d[0], m[1] + d[1], m[2] + d[2]], new_ls);
                added += 1;
            }
        }
    }
    (added, split)
}

fn push_copy(g: &mut Gaussians, i: usize, mean: [f32; 3], log_scale: [f32; 3]) {
    g.means.push(mean);
    g.rotations.push(g.rotations[i]);
    g.log_scales.push(log_scale);
    g.opacity_logits.push(g.opacity_logits[i]);
    g.colors.push(g.colors[i]);
    g.anchors.push(g.anchors.get(i).copied().unwrap_or(0));
}

/// A standard normal sample (Box-Muller) from `rng`.
fn std_normal<R: Rng + ?Sized>(rng: &mut R) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Quality figures of a fitted map over its training views (no timing: that is the caller's).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FitMetrics {
    /// Mean PSNR over views, dB.
    pub psnr: f64,
    /// Mean PSNR over views as the reference evaluates it ([`loss::psnr_reference`]), dB.
    pub psnr_reference: f64,
    /// Mean SSIM over views.
    pub ssim: f64,
    /// Mean rendered-depth L1 against the views' depth, world units (None without depth).
    pub depth_l1_m: Option<f64>,
    pub iterations: u64,
    pub gaussians: usize,
}

/// Settings of [`fit_map`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitConfig {
    pub train: TrainConfig,
    /// Initialisation of each seeding view (from its depth; random depths without).
    pub init: InitOptions,
    /// Every `seed_every`-th view (0, k, 2k, ...) spawns Gaussians.
    pub seed_every: usize,
    /// Optimisation steps in total (views visited in seeded random order, epoch by epoch).
    pub iterations: u64,
    /// Prune Gaussians below this opacity every `prune_every` steps (0 disables).
    pub prune_every: u64,
    pub prune_opacity: f32,
    /// Densify (clone/split/prune) every this many steps, 0 disables (the default: not yet
    /// tuned for fitting; the reference uses 150 online).
    pub densify_every: u64,
    pub densify: DensifyConfig,
    /// Depth range of random initial points for views without depth (world units).
    pub random_depth: [f32; 2],
    /// Seed of every random choice.
    pub seed: u64,
    /// How the CPU kernels split their work (serial by default; the result does not depend
    /// on it).
    pub par: Par,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            train: TrainConfig::default(),
            init: InitOptions::default(),
            seed_every: 1,
            iterations: 1000,
            prune_every: 100,
            prune_opacity: 0.005,
            densify_every: 0,
            densify: DensifyConfig::default(),
            random_depth: [0.5, 5.0],
            seed: 0,
            par: Par::SERIAL,
        }
    }
}

/// Initial Gaussians for `views` per `cfg` (depth-based, or random depths without depth).
pub fn initial_gaussians(
    views: &[TrainView],
    cfg: &FitConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Gaussians> {
    let mut g = Gaussians::default();
    for (i, v) in views.iter().enumerate().step_by(cfg.seed_every.max(1)) {
        let depth = match &v.depth {
            Some(d) => d.clone(),
            None => {
                let [lo, hi] = cfg.random_depth;
                if !(lo > 0.0 && hi > lo) {
                    return Err(SplatError::Invalid(format!("bad random_depth {lo}..{hi}")));
                }
                (0..v.rgb.len() / 3)
                    .map(|_| rng.random_range(lo..hi))
                    .collect()
            }
        };
        let gi = init_from_rgbd(&v.rgb, &depth, &v.camera, &cfg.init, i as u32, rng)?;
        g.means.extend(gi.means);
        g.rotations.extend(gi.rotations);
        g.log_scales.extend(gi.log_scales);
        g.opacity_logits.extend(gi.opacity_logits);
        g.colors.extend(gi.colors);
        g.anchors.extend(gi.anchors);
    }
    Ok(g)
}

/// Fits a map to posed views: initialise, optimise `cfg.iterations` steps, evaluate. `progress`
/// is called after every step with the step number and its stats (e.g. for a progress bar).
pub fn fit_map(
    views: Vec<TrainView>,
    cfg: &FitConfig,
    progress: impl FnMut(u64, &StepStats),
) -> Result<(Gaussians, FitMetrics)> {
    fit_loop(views, cfg, |t, v| t.step(v), progress)
}

/// [`fit_map`] with every step's forward and backward rasterizer pass on the WGSL kernels of
/// `ctx` ([`Trainer::step_gpu`]). Initialisation, losses, Adam, pruning and the final
/// evaluation ([`Trainer::evaluate`], the CPU reference renderer) are those of [`fit_map`], so
/// the metrics of both backends are measured the same way.
#[cfg(feature = "gpu")]
pub fn fit_map_gpu(
    views: Vec<TrainView>,
    cfg: &FitConfig,
    ctx: &crate::gpu::Context,
    progress: impl FnMut(u64, &StepStats),
) -> Result<(Gaussians, FitMetrics)> {
    fit_loop(views, cfg, |t, v| t.step_gpu(ctx, v), progress)
}

fn fit_loop(
    views: Vec<TrainView>,
    cfg: &FitConfig,
    mut step: impl FnMut(&mut Trainer, usize) -> Result<StepStats>,
    mut progress: impl FnMut(u64, &StepStats),
) -> Result<(Gaussians, FitMetrics)> {
    if views.is_empty() {
        return Err(SplatError::Invalid("fit_map: no views".into()));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let g = initial_gaussians(&views, cfg, &mut rng)?;
    let mut t = Trainer::new(g, views, cfg.train)?;
    t.par = cfg.par;
    let mut order: Vec<usize> = Vec::new();
    for it in 0..cfg.iterations {
        if order.is_empty() {
            order = (0..t.views.len()).collect();
            order.shuffle(&mut rng);
        }
        let v = order.pop().unwrap_or(0);
        let stats = step(&mut t, v)?;
        if cfg.prune_every > 0 && (it + 1) % cfg.prune_every == 0 {
            t.prune(cfg.prune_opacity);
        }
        if cfg.densify_every > 0 && (it + 1) % cfg.densify_every == 0 {
            t.densify(&cfg.densify, &mut rng);
        }
        progress(it + 1, &stats);
    }
    let m = t.evaluate()?;
    Ok((t.gaussians, m))
}
