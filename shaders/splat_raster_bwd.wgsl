// Backward step 1: one workgroup per tile walks the tile's Gaussians back to front. Every pixel
// computes its contribution to the Gaussian's 2D parameters; the 256 contributions are summed in
// a fixed order (16 pixels of a row in registers, then the 16 rows) and written to
// `part0..2[slot]` (the intersection's emission slot). No atomics, so the result is bit-identical
// on every run.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> proj: array<Proj>;
@group(0) @binding(2) var<storage, read> vals: array<u32>;
@group(0) @binding(3) var<storage, read> slot_gauss: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read> out_depth: array<f32>;
@group(0) @binding(6) var<storage, read> out_alpha: array<f32>;
@group(0) @binding(7) var<storage, read> out_tfinal: array<f32>;
@group(0) @binding(8) var<storage, read> out_last: array<u32>;
// Upstream gradients: per pixel (dL/dr, dL/dg, dL/db, dL/ddepth), and dL/dalpha.
@group(0) @binding(9) var<storage, read> grad_cd: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read> grad_alpha: array<f32>;
// Partials of intersection `slot`: components 0-3, 4-7 and 8-11 (split in three buffers to stay
// under the storage-binding size limit).
@group(0) @binding(11) var<storage, read_write> part0: array<vec4<f32>>;
@group(0) @binding(12) var<storage, read_write> part1: array<vec4<f32>>;
@group(0) @binding(13) var<storage, read_write> part2: array<vec4<f32>>;

// One workgroup of 16 threads per tile; thread r owns pixel row r of the tile (16 pixels), so the
// per-pixel sums over a row happen in registers and only 16 row sums per Gaussian go through
// shared memory. Gaussians are processed in batches of BATCH = 16 (one barrier pair per batch);
// thread b then reduces Gaussian b of the batch over the 16 rows, in row order.
const BATCH: u32 = 16u;

var<workgroup> red: array<f32, 3072>; // BATCH x 16 rows x NPART
var<workgroup> wg_range: vec2<u32>;

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let py = wid.y * TILE + lid;
    let tile = wid.y * cam.size.z + wid.x;
    if (lid == 0u) {
        wg_range = ranges[tile];
    }
    let range = workgroupUniformLoad(&wg_range);

    // Per-pixel state of this row: upstream colour gradient and dL/d(accumulated distance),
    // dL/d(accumulated alpha), transmittance, accumulated contribution from behind, blended end.
    var gcd: array<vec4<f32>, 16>;
    var gal: array<f32, 16>;
    var tcur: array<f32, 16>;
    var behind: array<f32, 16>;
    var lastp: array<u32, 16>;
    for (var q = 0u; q < TILE; q = q + 1u) {
        let px = wid.x * TILE + q;
        gcd[q] = vec4<f32>(0.0);
        gal[q] = 0.0;
        tcur[q] = 1.0;
        behind[q] = 0.0;
        lastp[q] = 0u; // outside the image: nothing blended
        if (px < cam.size.x && py < cam.size.y) {
            let idx = py * cam.size.x + px;
            let gin = grad_cd[idx];
            let a_acc = out_alpha[idx];
            var g_a = grad_alpha[idx];
            var g_dacc = 0.0;
            if (a_acc > 0.0) {
                let l = ray_len(cam, vec2<f32>(f32(px), f32(py)));
                g_dacc = gin.w / (l * a_acc);
                g_a = g_a - gin.w * out_depth[idx] / a_acc;
            }
            gcd[q] = vec4<f32>(gin.xyz, g_dacc);
            gal[q] = g_a;
            tcur[q] = out_tfinal[idx];
            // The background is the farthest layer: dC/d(alpha_i) gets -T_final bg / (1 - alpha_i).
            behind[q] = out_tfinal[idx] * dot(cam.bg.xyz, gin.xyz);
            lastp[q] = out_last[idx];
        }
    }

    var i_end = range.y;
    loop {
        if (i_end <= range.x) {
            break;
        }
        var i_start = range.x;
        if (i_end - range.x > BATCH) {
            i_start = i_end - BATCH;
        }
        let nb = i_end - i_start;
        for (var b = 0u; b < BATCH; b = b + 1u) {
            var c: array<f32, 12>;
            for (var k = 0u; k < NPART; k = k + 1u) {
                c[k] = 0.0;
            }
            if (b < nb) {
                let i = i_end - 1u - b;
                let p = proj[slot_gauss[vals[i]]];
                let conic = p.p1.xyz;
                for (var q = 0u; q < TILE; q = q + 1u) {
                    if (i >= lastp[q]) {
                        continue;
                    }
                    let pix = vec2<f32>(f32(wid.x * TILE + q), f32(py));
                    let d = p.p0.xy - pix;
                    let al = splat_alpha(conic, p.p0.w, d, cam.opts.y, cam.opts.z);
                    let alpha = al.x;
                    if (alpha == 0.0) {
                        continue;
                    }
                    let gq = gcd[q];
                    let t_i = tcur[q] / (1.0 - alpha);
                    let dist = p.p1.w + dot(p.p3.xy, d);
                    let f = dot(p.p2.xyz, gq.xyz) + dist * gq.w + gal[q];
                    let d_alpha = t_i * f - behind[q] / (1.0 - alpha);
                    behind[q] = behind[q] + f * alpha * t_i;
                    tcur[q] = t_i;
                    let w = alpha * t_i;
                    let d_dist = w * gq.w;
                    var d_op = 0.0;
                    var d_pow = 0.0;
                    if (p.p0.w * al.y < cam.opts.y) {
                        d_op = d_alpha * al.y;
                        d_pow = d_alpha * p.p0.w * al.y;
                    }
                    c[0] = c[0] - d_pow * (conic.x * d.x + conic.y * d.y) + d_dist * p.p3.x;
                    c[1] = c[1] - d_pow * (conic.z * d.y + conic.y * d.x) + d_dist * p.p3.y;
                    c[2] = c[2] - 0.5 * d_pow * d.x * d.x;
                    c[3] = c[3] - d_pow * d.x * d.y;
                    c[4] = c[4] - 0.5 * d_pow * d.y * d.y;
                    c[5] = c[5] + d_op;
                    c[6] = c[6] + w * gq.x;
                    c[7] = c[7] + w * gq.y;
                    c[8] = c[8] + w * gq.z;
                    c[9] = c[9] + d_dist;
                    c[10] = c[10] + d_dist * d.x;
                    c[11] = c[11] + d_dist * d.y;
                }
            }
            let base = (b * TILE + lid) * NPART;
            for (var k = 0u; k < NPART; k = k + 1u) {
                red[base + k] = c[k];
            }
        }
        workgroupBarrier();
        if (lid < nb) {
            let slot = vals[i_end - 1u - lid];
            var s0 = vec4<f32>(0.0);
            var s1 = vec4<f32>(0.0);
            var s2 = vec4<f32>(0.0);
            for (var r = 0u; r < TILE; r = r + 1u) {
                let base = (lid * TILE + r) * NPART;
                s0 = s0 + vec4<f32>(red[base], red[base + 1u], red[base + 2u], red[base + 3u]);
                s1 = s1 + vec4<f32>(red[base + 4u], red[base + 5u], red[base + 6u], red[base + 7u]);
                s2 = s2 + vec4<f32>(red[base + 8u], red[base + 9u], red[base + 10u], red[base + 11u]);
            }
            part0[slot] = s0;
            part1[slot] = s1;
            part2[slot] = s2;
        }
        workgroupBarrier();
        i_end = i_start;
    }
}
