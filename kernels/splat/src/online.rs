//! The online Gaussian map of the SLAM graph (spec 10.2, 10.7, 10.8, 11.3): the keyframe views,
//! their anchored Gaussians, the mapping window, one iteration's losses and gradients, and the
//! densification / pruning / opacity-reset schedule of the reference, counted globally.
//!
//! There is no optimiser in here: an iteration's gradients leave as [`GaussianGrads`] and the
//! optimiser's step comes back ([`OnlineMap::apply_step`]). Every change of the Gaussians' layout
//! (appended for a keyframe, densified, pruned, moments reset) is queued as a [`LayoutChange`]
//! ([`OnlineMap::take_layout`]) so that an optimiser elsewhere (the `map.adam` actor) keeps its
//! per-Gaussian state aligned. Randomness only from the caller's generator.
//!
//! Frames: Gaussians live in the SLAM world of the trajectory (camera-to-world poses of
//! `trajectory.tum`, OpenCV camera axes); views hold world-to-camera poses. Units are the run's
//! (monocular) scale.

use std::collections::{BTreeMap, VecDeque};

use rand::Rng;
use rand::seq::SliceRandom;

use crate::adam::LayoutChange;
use crate::cpu::{Par, backward_with, forward_with};
use crate::error::{Result, SplatError};
use crate::init::{InitOptions, init_from_rgbd};
use crate::loss;
use crate::train::{DensifyConfig, PruneRule, TrainConfig, TrainView, clone_and_split, prune_mask};
use crate::types::{GaussianGrads, GaussianStep, Gaussians, OutputGrads};

/// The mapping schedule. `Default` is the reference's (spec 10.8, 14 "Training"); a CPU
/// schedule changes the iteration counts and the views per iteration.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapConfig {
    /// Loss weights and rasterizer constants of the online iterations (no SSIM, no exposure).
    pub train: TrainConfig,
    /// Newest keyframes in the window (reference 11).
    pub window: usize,
    /// Random non-window keyframes added to each iteration (reference 2).
    pub random_views: usize,
    /// At most this many of the window + random views are rendered per iteration: the newest
    /// keyframe and a seeded sample of the others (0: all of them, the reference).
    pub views_per_iter: usize,
    /// Iterations per mapped keyframe (reference 10).
    pub iters: u32,
    /// Iterations on the first keyframe alone, colour and depth terms only (reference 1050).
    pub init_iters: u32,
    /// Densify and prune every this many initial iterations, from 0 (reference 100).
    pub init_densify_every: u64,
    /// Global iteration at which every opacity is set to 0.01 during the initial iterations
    /// (reference 500; 0 never).
    pub init_opacity_reset_at: u64,
    /// Densification thresholds during the initial iterations (reference: min opacity 0.005,
    /// extent 180).
    pub init_densify: DensifyConfig,
    /// Densify and prune when `iteration % densify_every == densify_offset` (150, 50).
    pub densify_every: u64,
    pub densify_offset: u64,
    /// Online thresholds (reference: min opacity 0.7, clone/split 0.06, max scale 0.6).
    pub densify: DensifyConfig,
    /// Online prune of Gaussians whose screen radius exceeded this, pixels (reference 20; at
    /// another render size, scale it).
    pub max_screen_radius: f32,
    /// Gaussians not seen by any view of an iteration `% opacity_reset_every == 0` get opacity
    /// `opacity_reset_value` (reference 501 and 0.4; 0 disables).
    pub opacity_reset_every: u64,
    pub opacity_reset_value: f32,
    /// Keep 1 of this many valid pixels when seeding Gaussians: the first keyframe (reference 32)
    /// and the others (64).
    pub downsample_first: u32,
    pub downsample: u32,
    /// Seed scales by the reference's rule `sqrt(point_size · knn_d²)` (true) or the paper's
    /// mean distance to the 3 nearest neighbours (false); see [`InitOptions`].
    pub adaptive_point_size: bool,
    /// Estimate each keyframe's exposure `e^a I + b` online (the reference: only in the
    /// refinement, spec 10.7): a joining keyframe's exposure is fitted to the map's render at
    /// its pose and its Gaussians are seeded from its image with that exposure undone; in each
    /// iteration every view but the map's first keyframe (the gauge: the map's colours are
    /// in its exposure) refits its exposure to the current render and its colour loss is taken
    /// after it. A gain in closed form ([`loss::fit_exposure`]), no optimiser state.
    pub online_exposure: bool,
    /// The fit's pixel mask and limits.
    pub exposure_fit: loss::ExposureFit,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            train: TrainConfig::default(),
            window: 11,
            random_views: 2,
            views_per_iter: 0,
            iters: 10,
            init_iters: 1050,
            init_densify_every: 100,
            init_opacity_reset_at: 500,
            init_densify: DensifyConfig {
                grad_threshold: 2e-4,
                clone_max_scale: 0.01 * 180.0,
                min_opacity: 0.005,
                max_scale: 0.1 * 180.0,
            },
            densify_every: 150,
            densify_offset: 50,
            densify: DensifyConfig {
                min_opacity: 0.7,
                ..DensifyConfig::default()
            },
            max_screen_radius: 20.0,
            opacity_reset_every: 501,
            opacity_reset_value: 0.4,
            downsample_first: 32,
            downsample: 64,
            adaptive_point_size: true,
            online_exposure: false,
            exposure_fit: loss::ExposureFit::default(),
        }
    }
}

/// One keyframe as the map sees it.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Debug, PartialEq)]
pub struct MapView {
    /// Pose, intrinsics, colour and the tracked depth (z, world units, 0 = invalid).
    pub view: TrainView,
    /// Exposure `I' = e^a I + b`, `[a, b]`: of the refinement (spec 11.3), and online with
    /// [`MapConfig::online_exposure`] (zero otherwise).
    pub exposure: [f32; 2],
}

/// What one iteration saw.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct IterStats {
    /// Total loss over the iteration's views.
    pub loss: f64,
    /// Mean PSNR of the renders against their views, dB.
    pub psnr: f64,
    /// Views rendered.
    pub views: usize,
}

/// Counts of what the schedule did (for the run summary).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MapCounts {
    pub added: u64,
    pub cloned_or_split: u64,
    pub pruned: u64,
    pub opacity_resets: u64,
    pub iterations: u64,
}

/// The online map (module docs).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Debug)]
pub struct OnlineMap {
    pub config: MapConfig,
    pub gaussians: Gaussians,
    /// Keyframes by id (the input frame index of the keyframe).
    pub views: BTreeMap<u32, MapView>,
    /// The mapping window, newest first.
    pub window: VecDeque<u32>,
    /// Iterations so far, counted globally (initial ones included), as the reference does.
    pub iteration: u64,
    pub counts: MapCounts,
    grad2d_sum: Vec<f32>,
    grad2d_count: Vec<u32>,
    max_radius: Vec<f32>,
    /// Whether Gaussian `i` was visible in a view of the current iteration.
    seen: Vec<bool>,
    layout: Vec<LayoutChange>,
}

impl OnlineMap {
    pub fn new(config: MapConfig) -> Self {
        Self {
            config,
            gaussians: Gaussians::default(),
            views: BTreeMap::new(),
            window: VecDeque::new(),
            iteration: 0,
            counts: MapCounts::default(),
            grad2d_sum: Vec::new(),
            grad2d_count: Vec::new(),
            max_radius: Vec::new(),
            seen: Vec::new(),
            layout: Vec::new(),
        }
    }

    /// The layout changes since the last call, in order (for the optimiser's state).
    pub fn take_layout(&mut self) -> Vec<LayoutChange> {
        std::mem::take(&mut self.layout)
    }

    fn reset_stats(&mut self) {
        let n = self.gaussians.len();
        self.grad2d_sum = vec![0.0; n];
        self.grad2d_count = vec![0; n];
        self.max_radius = vec![0.0; n];
        self.seen = vec![false; n];
    }

    /// Adds keyframe `id`: seeds its Gaussians from its colour and depth (spec 10.2; 1 of
    /// `downsample_first` pixels for the first keyframe, 1 of `downsample` after), anchors them
    /// to `id` and puts the keyframe at the front of the window. Returns how many Gaussians were
    /// added. A keyframe already in the map only gets its view replaced.
    pub fn add_keyframe<R: Rng + ?Sized>(
        &mut self,
        id: u32,
        view: TrainView,
        rng: &mut R,
    ) -> Result<usize> {
        self.add_keyframe_with(id, view, Par::SERIAL, rng)
    }

    /// [`OnlineMap::add_keyframe`], with the render of the exposure fit
    /// ([`MapConfig::online_exposure`]) split over `par`'s workers.
    pub fn add_keyframe_with<R: Rng + ?Sized>(
        &mut self,
        id: u32,
        view: TrainView,
        par: Par,
        rng: &mut R,
    ) -> Result<usize> {
        view.check(id as usize)?;
        if self.views.contains_key(&id) {
            self.set_view(id, view)?;
            return Ok(0);
        }
        let depth = view
            .depth
            .clone()
            .ok_or_else(|| SplatError::Invalid(format!("keyframe {id}: no depth to seed from")))?;
        // The exposure of a joining keyframe against the map's colours: its Gaussians are
        // seeded in the map's colour space (its image with that exposure undone).
        let exposure = if self.config.online_exposure && !self.views.is_empty() {
            let (out, _) = forward_with(
                &self.gaussians,
                &view.camera,
                &self.config.train.render,
                par,
            )?;
            let fit = &self.config.exposure_fit;
            loss::fit_exposure(&out.color, &view.rgb, Some(&out.alpha), fit)?.unwrap_or([0.0; 2])
        } else {
            [0.0; 2]
        };
        let seed_rgb: std::borrow::Cow<'_, [f32]> = if exposure == [0.0; 2] {
            std::borrow::Cow::Borrowed(&view.rgb)
        } else {
            let gain = exposure[0].exp();
            std::borrow::Cow::Owned(
                view.rgb
                    .iter()
                    .map(|v| ((v - exposure[1]) / gain).clamp(0.0, 1.0))
                    .collect(),
            )
        };
        let opts = InitOptions {
            downsample: if self.views.is_empty() {
                self.config.downsample_first
            } else {
                self.config.downsample
            },
            adaptive_point_size: self.config.adaptive_point_size,
            ..InitOptions::default()
        };
        let g = init_from_rgbd(&seed_rgb, &depth, &view.camera, &opts, id, rng)?;
        drop(seed_rgb);
        let n = g.len();
        self.gaussians.extend(g);
        self.layout.push(LayoutChange::Append(n));
        self.counts.added += n as u64;
        // The reference resets the densification statistics of every Gaussian on an append.
        self.reset_stats();
        self.views.insert(id, MapView { view, exposure });
        self.window.retain(|k| *k != id);
        self.window.push_front(id);
        self.window.truncate(self.config.window.max(1));
        Ok(n)
    }

    /// Replaces keyframe `id`'s pose and tracked depth (the tracker's latest values; the
    /// reference overwrites them on every mapping call). Its Gaussians are not moved: that is
    /// [`crate::deform::deform`]'s job, called by the owner before.
    pub fn set_view(&mut self, id: u32, view: TrainView) -> Result<()> {
        view.check(id as usize)?;
        let v = self
            .views
            .get_mut(&id)
            .ok_or_else(|| SplatError::Invalid(format!("keyframe {id} is not in the map")))?;
        v.view = view;
        Ok(())
    }

    /// Moves the map's colours into the median keyframe exposure (the lower median of the
    /// keyframes' `a`; with [`MapConfig::online_exposure`] they are in the first keyframe's):
    /// every colour times `e^m`, every keyframe's `a` minus `m`. Renders are linear in the
    /// colours, so every render with its keyframe's exposure applied stays the same; the
    /// colours of `map.ply` and of renders without exposure are then those of a typical
    /// keyframe. Returns `m`; a second call returns 0 and changes nothing.
    pub fn normalise_exposure(&mut self) -> f32 {
        let mut a: Vec<f32> = self.views.values().map(|v| v.exposure[0]).collect();
        if a.is_empty() {
            return 0.0;
        }
        a.sort_by(f32::total_cmp);
        let m = a[(a.len() - 1) / 2];
        if m == 0.0 || !m.is_finite() {
            return 0.0;
        }
        let g = m.exp();
        for c in &mut self.gaussians.colors {
            for v in c {
                *v *= g;
            }
        }
        for v in self.views.values_mut() {
            v.exposure[0] -= m;
        }
        m
    }

    /// Drops keyframe `id`'s view (the tracker removed it). Its Gaussians stay and are
    /// re-anchored to the nearest older keyframe of the map (the newer one if none), so that
    /// later pose updates still move them. Returns how many were re-anchored.
    pub fn remove_keyframe(&mut self, id: u32) -> usize {
        if self.views.remove(&id).is_none() {
            return 0;
        }
        self.window.retain(|k| *k != id);
        let to = self
            .views
            .range(..id)
            .next_back()
            .or_else(|| self.views.range(id..).next())
            .map(|(k, _)| *k);
        let Some(to) = to else {
            return 0;
        };
        let mut n = 0;
        for a in &mut self.gaussians.anchors {
            if *a == id {
                *a = to;
                n += 1;
            }
        }
        n
    }

    /// The views of the next iteration: during the initial iterations the first keyframe alone;
    /// after, the window plus `random_views` other keyframes, cut to `views_per_iter` (the
    /// newest kept) when that is set.
    pub fn pick_views<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<u32> {
        let c = &self.config;
        let mut out: Vec<u32> = self.window.iter().copied().collect();
        let mut others: Vec<u32> = self
            .views
            .keys()
            .copied()
            .filter(|k| !self.window.contains(k))
            .collect();
        others.shuffle(rng);
        out.extend(others.into_iter().take(c.random_views));
        if c.views_per_iter > 0 && out.len() > c.views_per_iter {
            let mut rest = out.split_off(1);
            rest.shuffle(rng);
            out.extend(rest.into_iter().take(c.views_per_iter - 1));
        }
        out
    }

    /// Losses and gradients of one iteration over `ids` (spec 10.7): per view the masked colour
    /// L1, the inverse-depth L1 and (with a normal prior) the normal term; once the scale
    /// regulariser unless `initial` (the first keyframe's iterations use the first two terms
    /// only). Accumulates the densification statistics. The gradients are summed over views.
    pub fn gradients(
        &mut self,
        ids: &[u32],
        initial: bool,
        par: Par,
    ) -> Result<(GaussianGrads, IterStats)> {
        let n = self.gaussians.len();
        if self.grad2d_sum.len() != n {
            self.reset_stats();
        }
        let mut total = GaussianGrads::zeros(n);
        let mut stats = IterStats::default();
        let c = self.config.train;
        let gauge = self.views.keys().next().copied();
        for id in ids {
            let online_exposure = self.config.online_exposure && Some(*id) != gauge;
            let fit = self.config.exposure_fit;
            let mv = self
                .views
                .get_mut(id)
                .ok_or_else(|| SplatError::Invalid(format!("keyframe {id} is not in the map")))?;
            let (out, state) = forward_with(&self.gaussians, &mv.view.camera, &c.render, par)?;
            if online_exposure
                && let Some(e) =
                    loss::fit_exposure(&out.color, &mv.view.rgb, Some(&out.alpha), &fit)?
            {
                mv.exposure = e;
            }
            let mv = &*mv;
            let v = &mv.view;
            // The colour loss after the view's exposure (none unless `online_exposure`).
            let exposure =
                (mv.exposure != [0.0; 2]).then(|| loss::Exposure::gain_bias(mv.exposure));
            let img = exposure.map(|e| e.apply(&out.color));
            let shown = img.as_deref().unwrap_or(&out.color);
            let l1 = loss::l1_color(shown, &v.rgb, c.rgb_mask_threshold, c.lambda_color)?;
            let mut value = l1.value;
            let d_color = match &exposure {
                Some(e) => e.backward(&out.color, &l1.grad).0,
                None => l1.grad,
            };
            let psnr = loss::psnr(shown, &v.rgb);
            let mut grads = OutputGrads {
                color: d_color,
                ..OutputGrads::default()
            };
            if let (Some(target), true) = (&v.depth, c.lambda_depth > 0.0) {
                let l = loss::inverse_depth_l1(&out.depth, target, 0.01, c.lambda_depth)?;
                value += l.value;
                grads.depth = l.grad;
            }
            if let (Some(prior), false, true) = (&v.normal_prior, initial, c.lambda_normal > 0.0) {
                let l = loss::normal_cosine(&out.normal, prior, c.lambda_normal)?;
                value += l.value;
                grads.normal = l.grad;
            }
            let g = backward_with(&self.gaussians, &v.camera, &c.render, &state, &grads, par)?;
            for (i, p) in state.projected.iter().enumerate() {
                if p.visible() {
                    self.grad2d_sum[i] += g.mean2d_norm[i];
                    self.grad2d_count[i] += 1;
                    self.max_radius[i] = self.max_radius[i].max(p.radius);
                    self.seen[i] = true;
                }
            }
            add_grads(&mut total, &g);
            stats.loss += value;
            stats.psnr += psnr;
            stats.views += 1;
        }
        if !initial && c.lambda_scale > 0.0 {
            let (v, gs) = loss::scale_regularizer(&self.gaussians.log_scales, c.lambda_scale);
            stats.loss += v;
            for (a, b) in total.log_scales.iter_mut().zip(gs) {
                for k in 0..3 {
                    a[k] += b[k];
                }
            }
        }
        stats.psnr /= stats.views.max(1) as f64;
        Ok((total, stats))
    }

    /// Applies the optimiser's step, counts the iteration and runs the schedule's maintenance
    /// after it (densify and prune, opacity resets; spec 10.8). `initial` selects the initial
    /// iterations' schedule. The statistics of this iteration's visibility are cleared.
    pub fn apply_step<R: Rng + ?Sized>(
        &mut self,
        step: &GaussianStep,
        initial: bool,
        rng: &mut R,
    ) -> Result<()> {
        self.gaussians.apply_step(step)?;
        let it = self.iteration;
        self.iteration += 1;
        self.counts.iterations += 1;
        let c = self.config;
        if initial {
            if c.init_densify_every > 0 && it.is_multiple_of(c.init_densify_every) {
                self.densify_and_prune(&c.init_densify, None, f32::INFINITY, rng);
            }
            if c.init_opacity_reset_at > 0 && it == c.init_opacity_reset_at {
                let logit = logit(0.01);
                let all: Vec<usize> = (0..self.gaussians.len()).collect();
                for o in &mut self.gaussians.opacity_logits {
                    *o = logit;
                }
                self.counts.opacity_resets += all.len() as u64;
                self.layout.push(LayoutChange::Reset(all));
            }
        } else {
            let densify = c.densify_every > 0 && it % c.densify_every == c.densify_offset;
            if densify {
                let newest = self.window.front().copied();
                self.densify_and_prune(&c.densify, newest, c.max_screen_radius, rng);
            } else if c.opacity_reset_every > 0 && it.is_multiple_of(c.opacity_reset_every) {
                let logit = logit(c.opacity_reset_value);
                let unseen: Vec<usize> = (0..self.gaussians.len())
                    .filter(|&i| !self.seen.get(i).copied().unwrap_or(false))
                    .collect();
                for &i in &unseen {
                    self.gaussians.opacity_logits[i] = logit;
                }
                self.counts.opacity_resets += unseen.len() as u64;
                if !unseen.is_empty() {
                    self.layout.push(LayoutChange::Reset(unseen));
                }
            }
        }
        self.seen = vec![false; self.gaussians.len()];
        Ok(())
    }

    /// Clone/split, then prune: opacity below `cfg.min_opacity` (Gaussians anchored to `exempt`,
    /// the newest keyframe, are spared this test), screen radius above `max_radius` px, or
    /// largest scale above `cfg.max_scale`.
    fn densify_and_prune<R: Rng + ?Sized>(
        &mut self,
        cfg: &DensifyConfig,
        exempt: Option<u32>,
        max_radius: f32,
        rng: &mut R,
    ) {
        let n = self.gaussians.len();
        let (added, split) = clone_and_split(
            &mut self.gaussians,
            &self.grad2d_sum,
            &self.grad2d_count,
            cfg,
            rng,
        );
        if added > 0 {
            self.layout.push(LayoutChange::Append(added));
        }
        self.counts.cloned_or_split += added as u64;
        let g = &self.gaussians;
        let keep = prune_mask(g, n, &split, cfg, |i| {
            if i < n && self.max_radius.get(i).is_some_and(|r| *r > max_radius) {
                PruneRule::Prune
            } else if exempt.is_some_and(|e| g.anchors[i] == e) {
                PruneRule::SpareOpacity
            } else {
                PruneRule::Normal
            }
        });
        let removed = keep.iter().filter(|k| !**k).count();
        if removed > 0 {
            self.gaussians.retain(&keep);
            self.layout.push(LayoutChange::Retain(keep));
        }
        self.counts.pruned += removed as u64;
        self.reset_stats();
    }
}

fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// `a += b` over every per-Gaussian gradient and the pose gradient.
pub fn add_grads(a: &mut GaussianGrads, b: &GaussianGrads) {
    fn add<const W: usize>(x: &mut [[f32; W]], d: &[[f32; W]]) {
        for (p, q) in x.iter_mut().zip(d) {
            for k in 0..W {
                p[k] += q[k];
            }
        }
    }
    add(&mut a.means, &b.means);
    add(&mut a.rotations, &b.rotations);
    add(&mut a.log_scales, &b.log_scales);
    for (p, q) in a.opacity_logits.iter_mut().zip(&b.opacity_logits) {
        *p += q;
    }
    add(&mut a.colors, &b.colors);
    for (p, q) in a.mean2d_norm.iter_mut().zip(&b.mean2d_norm) {
        *p += q;
    }
    for k in 0..6 {
        a.pose[k] += b.pose[k];
    }
}

/// Settings of the joint pose + map refinement at the end of the stream (spec 11.3).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineConfig {
    /// Iterations, one random keyframe each (reference 2000 on Replica, 26000 on ScanNet).
    pub iters: u32,
    /// Weight of `1 - SSIM` against the unmasked L1 (reference 0.2).
    pub lambda_ssim: f32,
    /// The means' learning rate decays log-linearly to this factor of its online value over
    /// `iters + 1000` iterations (reference 9.6e-6 / 9.6e-4).
    pub lr_final_factor: f32,
    /// Optimise each keyframe's pose (reference true).
    pub poses: bool,
    /// Optimise each keyframe's exposure `e^a I + b` (reference: ScanNet true, Replica false).
    pub exposure: bool,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            iters: 2000,
            lambda_ssim: 0.2,
            lr_final_factor: 0.01,
            poses: true,
            exposure: true,
        }
    }
}

impl RefineConfig {
    /// The means' learning-rate factor at refinement iteration `it` (spec 11.3).
    pub fn lr_means_factor(&self, it: u32) -> f32 {
        let tau = (it as f64 / (self.iters as f64 + 1000.0)).min(1.0);
        (tau * (self.lr_final_factor as f64).ln()).exp() as f32
    }
}

/// Gradients of one refinement iteration on keyframe `id`.
#[derive(Clone, Debug, PartialEq)]
pub struct RefineGrads {
    pub gaussians: GaussianGrads,
    /// dL/d(tau, phi) of the left-perturbation twist of the keyframe's `T_cw` (translation
    /// first), then dL/da and dL/db of its exposure.
    pub camera: [f32; 8],
    pub loss: f64,
    pub psnr: f64,
}

impl OnlineMap {
    /// Losses and gradients of one refinement iteration on keyframe `id` (spec 11.3): the
    /// render with the keyframe's exposure applied, `(1-λ) L1 + λ (1 - SSIM)` plus the online
    /// colour and inverse-depth terms and (with a prior) the normal term; no scale regulariser.
    pub fn refine_gradients(&self, id: u32, cfg: &RefineConfig, par: Par) -> Result<RefineGrads> {
        let mv = self
            .views
            .get(&id)
            .ok_or_else(|| SplatError::Invalid(format!("keyframe {id} is not in the map")))?;
        let v = &mv.view;
        let c = self.config.train;
        let (out, state) = forward_with(&self.gaussians, &v.camera, &c.render, par)?;
        let gain = mv.exposure[0].exp();
        let exposure = loss::Exposure::gain_bias(mv.exposure);
        let img = exposure.apply(&out.color);
        let (w, h) = (v.camera.width as usize, v.camera.height as usize);
        let lam = cfg.lambda_ssim;
        let plain = loss::l1_color(&img, &v.rgb, -1.0, 1.0 - lam)?;
        let masked = loss::l1_color(&img, &v.rgb, c.rgb_mask_threshold, c.lambda_color)?;
        let (s, gs) = loss::ssim(&img, &v.rgb, w, h)?;
        let mut value = plain.value + masked.value + lam as f64 * (1.0 - s);
        let d_img: Vec<f32> = (0..img.len())
            .map(|k| plain.grad[k] + masked.grad[k] - lam * gs[k])
            .collect();
        let (d_color, eg) = exposure.backward(&out.color, &d_img);
        let mut grads = OutputGrads {
            color: d_color,
            ..OutputGrads::default()
        };
        if let (Some(target), true) = (&v.depth, c.lambda_depth > 0.0) {
            let l = loss::inverse_depth_l1(&out.depth, target, 0.01, c.lambda_depth)?;
            value += l.value;
            grads.depth = l.grad;
        }
        if let (Some(prior), true) = (&v.normal_prior, c.lambda_normal > 0.0) {
            let l = loss::normal_cosine(&out.normal, prior, c.lambda_normal)?;
            value += l.value;
            grads.normal = l.grad;
        }
        let g = backward_with(&self.gaussians, &v.camera, &c.render, &state, &grads, par)?;
        let mut camera = [0.0f32; 8];
        if cfg.poses {
            camera[..6].copy_from_slice(&g.pose);
        }
        if cfg.exposure {
            // d/da of e^a I: gain times the diagonal of dL/dM; d/db: the bias gradient summed.
            camera[6] = gain * (eg.matrix[0][0] + eg.matrix[1][1] + eg.matrix[2][2]);
            camera[7] = eg.bias[0] + eg.bias[1] + eg.bias[2];
        }
        Ok(RefineGrads {
            gaussians: g,
            camera,
            loss: value,
            psnr: loss::psnr(&img, &v.rgb),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adam::{Adam, AdamConfig};
    use crate::types::RenderCamera;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A textured plane at depth 2 seen by a camera at `x`.
    fn view(x: f32) -> TrainView {
        let (w, h) = (48u32, 36u32);
        let camera = RenderCamera {
            width: w,
            height: h,
            fx: 40.0,
            fy: 40.0,
            cx: 23.5,
            cy: 17.5,
            rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t_cw: [-x, 0.0, 0.0],
        };
        let mut rgb = Vec::new();
        for y in 0..h {
            for xx in 0..w {
                let wx = (xx as f32 - 23.5) / 40.0 * 2.0 + x;
                let wy = (y as f32 - 17.5) / 40.0 * 2.0;
                let t = (3.0 * wx).sin() * (2.0 * wy).cos();
                rgb.extend([0.5 + 0.4 * t, 0.5 - 0.3 * t, 0.4 + 0.2 * (5.0 * wx).cos()]);
            }
        }
        TrainView {
            camera,
            rgb,
            depth: Some(vec![2.0; (w * h) as usize]),
            normal_prior: None,
        }
    }

    fn small_config() -> MapConfig {
        MapConfig {
            init_iters: 30,
            iters: 10,
            downsample_first: 2,
            downsample: 4,
            densify_every: 7,
            densify_offset: 3,
            opacity_reset_every: 0,
            init_opacity_reset_at: u64::MAX,
            ..MapConfig::default()
        }
    }

    /// Runs the map with a local Adam that follows the layout changes.
    fn run(map: &mut OnlineMap, adam: &mut Adam, rng: &mut ChaCha8Rng, iters: u32, initial: bool) {
        for _ in 0..iters {
            let ids = if initial {
                vec![*map.window.back().unwrap()]
            } else {
                map.pick_views(rng)
            };
            let (g, _) = map.gradients(&ids, initial, Par::SERIAL).unwrap();
            for ch in map.take_layout() {
                adam.apply_layout(&ch).unwrap();
            }
            let d = adam.delta(&g, 1.0).unwrap();
            map.apply_step(&d, initial, rng).unwrap();
        }
        for ch in map.take_layout() {
            adam.apply_layout(&ch).unwrap();
        }
    }

    #[test]
    fn mapping_iterations_fit_the_keyframes_and_keep_the_optimiser_aligned() {
        let mut map = OnlineMap::new(small_config());
        let mut adam = Adam::new(AdamConfig::default(), 0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        map.add_keyframe(0, view(0.0), &mut rng).unwrap();
        let before = map.gradients(&[0], true, Par::SERIAL).unwrap().1.psnr;
        run(&mut map, &mut adam, &mut rng, 30, true);
        for k in 1..4 {
            map.add_keyframe(k, view(0.1 * k as f32), &mut rng).unwrap();
            run(&mut map, &mut adam, &mut rng, 10, false);
            assert_eq!(
                adam.len(),
                map.gaussians.len(),
                "optimiser state follows the layout"
            );
        }
        let after = map
            .gradients(&[0, 1, 2, 3], false, Par::SERIAL)
            .unwrap()
            .1
            .psnr;
        assert!(after > before + 3.0, "psnr {before} -> {after}");
        assert!(
            map.counts.cloned_or_split + map.counts.pruned > 0,
            "{:?}",
            map.counts
        );
        assert_eq!(map.iteration, 60);
        assert!(
            map.gaussians
                .anchors
                .iter()
                .all(|a| map.views.contains_key(a))
        );
    }

    /// `view(x)` as a camera with another exposure would see it: `e^a I + b`.
    fn exposed(x: f32, a: f32, b: f32) -> TrainView {
        let mut v = view(x);
        for c in &mut v.rgb {
            *c = a.exp() * *c + b;
        }
        v
    }

    /// Maps keyframes at x = 0, 0.1, 0.2, 0.3 whose exposures alternate, and returns the map
    /// and the PSNR of the first keyframe's render against its image.
    fn map_with_exposures(online_exposure: bool) -> (OnlineMap, f64) {
        let mut map = OnlineMap::new(MapConfig {
            online_exposure,
            ..small_config()
        });
        let mut adam = Adam::new(AdamConfig::default(), 0);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        map.add_keyframe(0, view(0.0), &mut rng).unwrap();
        run(&mut map, &mut adam, &mut rng, 30, true);
        for k in 1..4 {
            let v = if k % 2 == 1 {
                exposed(0.1 * k as f32, 0.25, 0.0)
            } else {
                view(0.1 * k as f32)
            };
            map.add_keyframe(k, v, &mut rng).unwrap();
            run(&mut map, &mut adam, &mut rng, 20, false);
        }
        let v = &map.views[&0].view;
        let (out, _) = forward_with(
            &map.gaussians,
            &v.camera,
            &map.config.train.render,
            Par::SERIAL,
        )
        .unwrap();
        let psnr = loss::psnr(&out.color, &v.rgb);
        (map, psnr)
    }

    #[test]
    fn online_exposure_recovers_each_keyframes_exposure_and_keeps_the_colours() {
        let (plain, psnr_plain) = map_with_exposures(false);
        let (map, psnr) = map_with_exposures(true);
        assert!(plain.views.values().all(|v| v.exposure == [0.0; 2]));
        assert_eq!(
            map.views[&0].exposure, [0.0; 2],
            "the first keyframe is the gauge"
        );
        // Gain and bias trade off a little; what counts is the colours they give over the
        // image's range.
        let off = |e: [f32; 2], truth: [f32; 2]| {
            [0.1f32, 0.5, 0.9]
                .iter()
                .map(|x| ((e[0].exp() * x + e[1]) - (truth[0].exp() * x + truth[1])).abs())
                .fold(0.0f32, f32::max)
        };
        for (k, truth) in [(1, [0.25, 0.0]), (2, [0.0, 0.0]), (3, [0.25, 0.0])] {
            let e = map.views[&k].exposure;
            assert!(off(e, truth) < 0.03, "{k}: {e:?} against {truth:?}");
        }
        // Without it, the brighter keyframes' colours leak into the map.
        assert!(psnr > psnr_plain + 3.0, "{psnr_plain} -> {psnr}");
        // The median exposure as the map's: renders with each keyframe's exposure unchanged.
        let render = |m: &OnlineMap, k: u32| {
            let v = &m.views[&k];
            let (out, _) = forward_with(
                &m.gaussians,
                &v.view.camera,
                &m.config.train.render,
                Par::SERIAL,
            )
            .unwrap();
            let g = v.exposure[0].exp();
            out.color.iter().map(|c| g * c).collect::<Vec<f32>>()
        };
        let before: Vec<Vec<f32>> = (0..4).map(|k| render(&map, k)).collect();
        let mut moved = map.clone();
        let m = moved.normalise_exposure();
        assert_eq!(
            m, map.views[&2].exposure[0],
            "the lower median of 0, ~0, ~0.25, ~0.25"
        );
        assert_eq!(moved.views[&2].exposure[0], 0.0);
        assert_eq!(moved.views[&0].exposure[0], -m);
        for k in 0..4 {
            let after = render(&moved, k);
            let d = after
                .iter()
                .zip(&before[k as usize])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-5, "{k}: {d}");
        }
        assert_eq!(moved.normalise_exposure(), 0.0, "idempotent");
    }

    #[test]
    fn window_views_and_removal() {
        let mut map = OnlineMap::new(MapConfig {
            window: 3,
            random_views: 1,
            views_per_iter: 2,
            ..small_config()
        });
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for k in 0..6 {
            map.add_keyframe(10 * k, view(0.05 * k as f32), &mut rng)
                .unwrap();
        }
        assert_eq!(map.window, [50, 40, 30]);
        for _ in 0..20 {
            let v = map.pick_views(&mut rng);
            assert_eq!(v.len(), 2);
            assert_eq!(v[0], 50, "the newest keyframe is always rendered");
        }
        let count = |m: &OnlineMap, k: u32| m.gaussians.anchors.iter().filter(|a| **a == k).count();
        let (n10, n20) = (count(&map, 10), count(&map, 20));
        assert!(n20 > 0);
        assert_eq!(map.remove_keyframe(20), n20);
        assert_eq!(count(&map, 20), 0);
        assert_eq!(
            count(&map, 10),
            n10 + n20,
            "re-anchored to the nearest older keyframe"
        );
        assert!(
            map.add_keyframe(
                70,
                TrainView {
                    depth: None,
                    ..view(0.0)
                },
                &mut rng
            )
            .is_err()
        );
    }

    #[test]
    fn refinement_gradients_match_finite_differences_of_exposure() {
        let mut map = OnlineMap::new(small_config());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        map.add_keyframe(0, view(0.0), &mut rng).unwrap();
        let cfg = RefineConfig::default();
        map.views.get_mut(&0).unwrap().exposure = [0.1, 0.02];
        let g = map.refine_gradients(0, &cfg, Par::SERIAL).unwrap();
        for k in 0..2 {
            let h = 1e-3f32;
            let mut lo = map.clone();
            lo.views.get_mut(&0).unwrap().exposure[k] -= h;
            let mut hi = map.clone();
            hi.views.get_mut(&0).unwrap().exposure[k] += h;
            let fd = (hi.refine_gradients(0, &cfg, Par::SERIAL).unwrap().loss
                - lo.refine_gradients(0, &cfg, Par::SERIAL).unwrap().loss)
                / (2.0 * h as f64);
            let an = g.camera[6 + k] as f64;
            assert!(
                (fd - an).abs() < 0.05 * fd.abs().max(1e-3),
                "exposure {k}: analytic {an} fd {fd}"
            );
        }
        assert!((cfg.lr_means_factor(0) - 1.0).abs() < 1e-6);
        assert!((cfg.lr_means_factor(3000) - 0.01).abs() < 1e-6);
    }
}
