//! The CPU kernels give bit-identical results for every thread count, and the counting-sort tile
//! binning equals a global sort of `(tile, depth, index)` keys.

mod common;

use hislam_splat::cpu::forward::{bin_tiles_with, project_all};
use hislam_splat::cpu::{Par, backward_with, forward_with, tile_grid};
use hislam_splat::{OutputGrads, RenderOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let cam = common::camera(150, 100);
    let mut g = common::random_scene(3, 3000, &cam, 0.5, 6.0, 0.02);
    let d = common::degenerate_scene(&cam, true);
    g.means.extend(d.means);
    g.rotations.extend(d.rotations);
    g.log_scales.extend(d.log_scales);
    g.opacity_logits.extend(d.opacity_logits);
    g.colors.extend(d.colors);
    g.anchors.extend(d.anchors);
    let opts = RenderOptions::default();
    let n = (cam.width * cam.height) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut r = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    let og = OutputGrads {
        color: r(3 * n),
        depth: r(n),
        alpha: r(n),
        normal: r(3 * n),
    };
    let (o1, s1) = forward_with(&g, &cam, &opts, Par::SERIAL).expect("forward");
    let g1 = backward_with(&g, &cam, &opts, &s1, &og, Par::SERIAL).expect("backward");
    assert!(s1.list.len() > g.len(), "scene too sparse");
    for threads in [2, 3, 7] {
        let par = common::threads::par(threads);
        let (o, s) = forward_with(&g, &cam, &opts, par).expect("forward");
        assert_eq!(o.color.len(), o1.color.len());
        for (a, b) in [
            (&o.color, &o1.color),
            (&o.depth, &o1.depth),
            (&o.alpha, &o1.alpha),
            (&o.normal, &o1.normal),
            (&s.final_t, &s1.final_t),
        ] {
            assert!(bits(a) == bits(b), "forward differs with {threads} threads");
        }
        assert_eq!(s.list, s1.list);
        assert_eq!(s.n_contrib, s1.n_contrib);
        assert_eq!(s.pairs_evaluated, s1.pairs_evaluated);
        let gr = backward_with(&g, &cam, &opts, &s, &og, par).expect("backward");
        assert!(gr == g1, "backward differs with {threads} threads");
        let flat = |v: &[[f32; 3]]| bits(&v.iter().flatten().copied().collect::<Vec<_>>());
        assert!(flat(&gr.means) == flat(&g1.means) && bits(&gr.pose) == bits(&g1.pose));
    }
}

#[test]
fn binning_equals_a_global_sort() {
    let cam = common::camera(200, 120);
    let g = common::random_scene(4, 5000, &cam, 0.3, 8.0, 0.03);
    let opts = RenderOptions::default();
    let projected = project_all(&g, &cam, &opts, Par::SERIAL);
    let (tx, ty) = tile_grid(cam.width, cam.height);
    let mut keys: Vec<(u64, u32)> = Vec::new();
    for (i, p) in projected.iter().enumerate().filter(|(_, p)| p.visible()) {
        for y in p.tile_min[1]..p.tile_max[1] {
            for x in p.tile_min[0]..p.tile_max[0] {
                let tile = (y * tx + x) as u64;
                keys.push(((tile << 32) | p.depth.to_bits() as u64, i as u32));
            }
        }
    }
    keys.sort_unstable();
    assert!(keys.len() > g.len(), "scene too sparse");
    for par in [Par::SERIAL, common::threads::par(3)] {
        let (list, ranges) = bin_tiles_with(&projected, tx, ty, par);
        assert_eq!(list, keys.iter().map(|k| k.1).collect::<Vec<_>>());
        for (t, r) in ranges.iter().enumerate() {
            let (s, e) = (r[0] as usize, r[1] as usize);
            assert!(keys[s..e].iter().all(|k| (k.0 >> 32) as usize == t));
        }
        assert_eq!(ranges.last().map(|r| r[1] as usize), Some(keys.len()));
    }
}
