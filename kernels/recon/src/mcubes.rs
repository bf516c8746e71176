//! Marching cubes over a [`TsdfVolume`]: the zero level set of the fused TSDF as a coloured
//! triangle mesh.
//!
//! A cube joins the 8 voxel centres `(i..=i+1, j..=j+1, k..=k+1)`; it is meshed when all 8 have
//! a weight `> weight_threshold` (observed more often than that: Open3D's `weight_threshold`,
//! so the spec's values mean the same) and their signs differ (inside: `tsdf < 0`). Vertices lie on the cube edges that change sign, at the linear zero crossing
//! `t = f0 / (f0 - f1)`, colour interpolated the same way; each edge's vertex is shared by the
//! cubes around it, so the mesh is connected.
//!
//! The triangulation table is derived, not transcribed: on each cube face the crossing edges are
//! joined by segments (a face with four crossings cuts off its two inside corners, a rule that
//! depends on that face alone, so neighbouring cubes agree and the surface is closed), the
//! segments are oriented and chained into loops, and each loop is fanned into triangles.
//! Triangles wind counter-clockwise seen from outside (the normal `(b - a) × (c - a)` points
//! towards positive TSDF, the free space in front of the surface).

use std::collections::HashMap;

use crate::tsdf::{BLOCK, TsdfVolume};

/// A coloured triangle mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions (world units of the volume).
    pub vertices: Vec<[f32; 3]>,
    /// 8-bit RGB per vertex.
    pub colors: Vec<[u8; 3]>,
    /// Triangles as vertex indices, counter-clockwise seen from outside.
    pub faces: Vec<[u32; 3]>,
}

/// Corner `c` of a cube is at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`.
fn corner(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The 12 cube edges as (lower corner, axis), in a fixed order.
fn edges() -> [(usize, usize); 12] {
    let mut e = [(0, 0); 12];
    let mut n = 0;
    for axis in 0..3 {
        for c in 0..8 {
            if c & (1 << axis) == 0 {
                e[n] = (c, axis);
                n += 1;
            }
        }
    }
    e
}

fn edge_index(edges: &[(usize, usize); 12], a: usize, b: usize) -> usize {
    let (lo, hi) = (a.min(b), a.max(b));
    let axis = (hi ^ lo).trailing_zeros() as usize;
    edges
        .iter()
        .position(|&(c, ax)| c == lo && ax == axis)
        .unwrap_or(0)
}

/// Per corner-sign configuration (bit `c` set: corner `c` inside), the loops of edge indices.
pub(crate) fn case_table() -> Vec<Vec<Vec<usize>>> {
    let edges = edges();
    let mid = |e: usize| -> [f64; 3] {
        let (c, axis) = edges[e];
        let p = corner(c);
        std::array::from_fn(|a| p[a] as f64 + if a == axis { 0.5 } else { 0.0 })
    };
    let mut table = Vec::with_capacity(256);
    for mask in 0..256usize {
        let inside = |c: usize| mask & (1 << c) != 0;
        // Directed segments a -> b between edge indices.
        let mut next: [Option<usize>; 12] = [None; 12];
        for axis in 0..3 {
            for side in 0..2 {
                let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
                let at = |ub: usize, uc: usize| (side << axis) | (ub << b) | (uc << c);
                let cyc = [at(0, 0), at(1, 0), at(1, 1), at(0, 1)];
                let mut n = [0.0f64; 3];
                n[axis] = if side == 1 { 1.0 } else { -1.0 };
                let face_edge = |i: usize| edge_index(&edges, cyc[i], cyc[(i + 1) % 4]);
                let crossing: Vec<usize> = (0..4)
                    .filter(|&i| inside(cyc[i]) != inside(cyc[(i + 1) % 4]))
                    .collect();
                let mut segs: Vec<(usize, usize, usize)> = Vec::new();
                match crossing.len() {
                    2 => {
                        let Some(&ref_c) = cyc.iter().find(|&&k| inside(k)) else {
                            continue;
                        };
                        segs.push((face_edge(crossing[0]), face_edge(crossing[1]), ref_c));
                    }
                    4 => {
                        for (i, &k) in cyc.iter().enumerate() {
                            if inside(k) {
                                segs.push((face_edge((i + 3) % 4), face_edge(i), k));
                            }
                        }
                    }
                    _ => {}
                }
                for (ea, eb, rc) in segs {
                    let (pa, pb) = (mid(ea), mid(eb));
                    let pc = corner(rc).map(|v| v as f64);
                    let s = [pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]];
                    let sxn = [
                        s[1] * n[2] - s[2] * n[1],
                        s[2] * n[0] - s[0] * n[2],
                        s[0] * n[1] - s[1] * n[0],
                    ];
                    let side_of = (0..3).map(|k| sxn[k] * (pc[k] - pa[k])).sum::<f64>();
                    let (from, to) = if side_of > 0.0 { (ea, eb) } else { (eb, ea) };
                    next[from] = Some(to);
                }
            }
        }
        let mut seen = [false; 12];
        let mut loops = Vec::new();
        for start in 0..12 {
            if seen[start] || next[start].is_none() {
                continue;
            }
            let mut lp = vec![start];
            seen[start] = true;
            let mut e = start;
            while let Some(n) = next[e] {
                if n == start || seen[n] {
                    break;
                }
                seen[n] = true;
                lp.push(n);
                e = n;
            }
            loops.push(lp);
        }
        table.push(loops);
    }
    table
}

/// The mesh of the volume's zero level set over cubes whose voxels were all observed more than
/// `weight_threshold` times.
pub fn extract_mesh(vol: &TsdfVolume, weight_threshold: f32) -> Mesh {
    let table = case_table();
    let edges = edges();
    let voxel = vol.params.voxel;
    // Unobserved voxels (weight 0) never join a cube, whatever the threshold.
    let weight_threshold = weight_threshold.max(0.0);
    let mut mesh = Mesh::default();
    let mut ids: HashMap<([i64; 3], usize), u32> = HashMap::new();
    const P: usize = BLOCK + 1;
    let mut tsdf = vec![0.0f32; P * P * P];
    let mut weight = vec![0.0f32; P * P * P];
    let mut color = vec![[0.0f32; 3]; P * P * P];
    for key in vol.blocks.keys() {
        // This block's voxels and the first layer of its +x/+y/+z neighbours.
        for z in 0..P {
            for y in 0..P {
                for x in 0..P {
                    let l = [x, y, z];
                    let mut nk = *key;
                    let mut li = [0usize; 3];
                    for a in 0..3 {
                        if l[a] == BLOCK {
                            nk[a] += 1;
                        } else {
                            li[a] = l[a];
                        }
                    }
                    let pi = (z * P + y) * P + x;
                    match vol.blocks.get(&nk) {
                        Some(b) => {
                            let i = (li[2] * BLOCK + li[1]) * BLOCK + li[0];
                            tsdf[pi] = b.tsdf[i];
                            weight[pi] = b.weight[i];
                            color[pi] = b.color[i];
                        }
                        None => weight[pi] = 0.0,
                    }
                }
            }
        }
        for z in 0..BLOCK {
            for y in 0..BLOCK {
                for x in 0..BLOCK {
                    let idx = |c: usize| {
                        let o = corner(c);
                        ((z + o[2]) * P + (y + o[1])) * P + (x + o[0])
                    };
                    let mut mask = 0usize;
                    let mut ok = true;
                    for c in 0..8 {
                        let i = idx(c);
                        if weight[i] <= weight_threshold {
                            ok = false;
                            break;
                        }
                        if tsdf[i] < 0.0 {
                            mask |= 1 << c;
                        }
                    }
                    if !ok || mask == 0 || mask == 255 {
                        continue;
                    }
                    let base = [
                        key[0] as i64 * BLOCK as i64 + x as i64,
                        key[1] as i64 * BLOCK as i64 + y as i64,
                        key[2] as i64 * BLOCK as i64 + z as i64,
                    ];
                    let mut vid = |e: usize| -> u32 {
                        let (c, axis) = edges[e];
                        let o = corner(c);
                        let g: [i64; 3] = std::array::from_fn(|a| base[a] + o[a] as i64);
                        *ids.entry((g, axis)).or_insert_with(|| {
                            let (i0, i1) = (idx(c), idx(c | (1 << axis)));
                            let (f0, f1) = (tsdf[i0] as f64, tsdf[i1] as f64);
                            let t = f0 / (f0 - f1);
                            let p: [f32; 3] = std::array::from_fn(|a| {
                                let s = if a == axis { t } else { 0.0 };
                                ((g[a] as f64 + 0.5 + s) * voxel) as f32
                            });
                            let col: [u8; 3] = std::array::from_fn(|k| {
                                let v = color[i0][k] as f64 * (1.0 - t) + color[i1][k] as f64 * t;
                                (v.clamp(0.0, 1.0) * 255.0).round() as u8
                            });
                            mesh.vertices.push(p);
                            mesh.colors.push(col);
                            (mesh.vertices.len() - 1) as u32
                        })
                    };
                    for lp in &table[mask] {
                        let v: Vec<u32> = lp.iter().map(|&e| vid(e)).collect();
                        for k in 1..v.len().saturating_sub(1) {
                            mesh.faces.push([v[0], v[k], v[k + 1]]);
                        }
                    }
                }
            }
        }
    }
    mesh
}

impl TsdfVolume {
    /// [`extract_mesh`] of this volume.
    pub fn extract_mesh(&self, weight_threshold: f32) -> Mesh {
        extract_mesh(self, weight_threshold)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_chains_into_closed_loops_that_use_each_crossing_edge_once() {
        let edges = edges();
        let table = case_table();
        for (mask, loops) in table.iter().enumerate() {
            let mut used = [0u32; 12];
            for lp in loops {
                assert!(lp.len() >= 3, "case {mask}: loop {lp:?}");
                for &e in lp {
                    used[e] += 1;
                }
            }
            for (e, &(c, axis)) in edges.iter().enumerate() {
                let crossing = ((mask >> c) & 1) != ((mask >> (c | (1 << axis))) & 1);
                assert_eq!(used[e], crossing as u32, "case {mask}: edge {e}");
            }
        }
        // Complementary cases have the same edges; one corner inside gives one triangle.
        assert_eq!(table[1].len(), 1);
        assert_eq!(table[1][0].len(), 3);
        assert!(table[0].is_empty() && table[255].is_empty());
    }
}
