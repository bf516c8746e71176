// Backward step 1: one workgroup per tile walks the tile's Gaussians back to front. Every pixel
// computes its contribution to the Gaussian's 2D parameters; the 256 contributions are summed in
// shared memory in a fixed order (16 partial sums of 16 pixels, then 16 of those) and written to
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

var<workgroup> red: array<f32, 3072>; // 256 pixels x NPART
var<workgroup> red2: array<f32, 192>; // NPART x 16
var<workgroup> wg_range: vec2<u32>;

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let px = wid.x * TILE + lid3.x;
    let py = wid.y * TILE + lid3.y;
    let inside = px < cam.size.x && py < cam.size.y;
    let tile = wid.y * cam.size.z + wid.x;
    if (lid == 0u) {
        wg_range = ranges[tile];
    }
    let range = workgroupUniformLoad(&wg_range);
    let pix = vec2<f32>(f32(px), f32(py));

    var gc = vec3<f32>(0.0);
    var g_dacc = 0.0;
    var g_a = 0.0;
    var t_cur = 1.0;
    var last = range.x;
    if (inside) {
        let idx = py * cam.size.x + px;
        let gcd = grad_cd[idx];
        gc = gcd.xyz;
        let a_acc = out_alpha[idx];
        g_a = grad_alpha[idx];
        if (a_acc > 0.0) {
            let l = ray_len(cam, pix);
            g_dacc = gcd.w / (l * a_acc);
            g_a = g_a - gcd.w * out_depth[idx] / a_acc;
        }
        t_cur = out_tfinal[idx];
        last = out_last[idx];
    }
    var behind = 0.0;

    var i = range.y;
    loop {
        if (i <= range.x) {
            break;
        }
        i = i - 1u;
        let slot = vals[i];
        var c: array<f32, 12>;
        for (var k = 0u; k < NPART; k = k + 1u) {
            c[k] = 0.0;
        }
        if (inside && i < last) {
            let p = proj[slot_gauss[slot]];
            let d = p.p0.xy - pix;
            let al = splat_alpha(p.p1.xyz, p.p0.w, d);
            let alpha = al.x;
            if (alpha > 0.0) {
                let t_i = t_cur / (1.0 - alpha);
                let dist = p.p1.w + dot(p.p3.xy, d);
                let f = dot(p.p2.xyz, gc) + dist * g_dacc + g_a;
                let d_alpha = t_i * f - behind / (1.0 - alpha);
                behind = behind + f * alpha * t_i;
                t_cur = t_i;
                let w = alpha * t_i;
                let d_dist = w * g_dacc;
                var d_op = 0.0;
                var d_pow = 0.0;
                if (p.p0.w * al.y < ALPHA_MAX) {
                    d_op = d_alpha * al.y;
                    d_pow = d_alpha * p.p0.w * al.y;
                }
                let conic = p.p1.xyz;
                c[0] = -d_pow * (conic.x * d.x + conic.y * d.y) + d_dist * p.p3.x;
                c[1] = -d_pow * (conic.z * d.y + conic.y * d.x) + d_dist * p.p3.y;
                c[2] = -0.5 * d_pow * d.x * d.x;
                c[3] = -d_pow * d.x * d.y;
                c[4] = -0.5 * d_pow * d.y * d.y;
                c[5] = d_op;
                c[6] = w * gc.x;
                c[7] = w * gc.y;
                c[8] = w * gc.z;
                c[9] = d_dist;
                c[10] = d_dist * d.x;
                c[11] = d_dist * d.y;
            }
        }
        for (var k = 0u; k < NPART; k = k + 1u) {
            red[lid * NPART + k] = c[k];
        }
        workgroupBarrier();
        if (lid < 192u) {
            let comp = lid / 16u;
            let part = lid % 16u;
            var s = 0.0;
            for (var q = 0u; q < 16u; q = q + 1u) {
                s = s + red[(part * 16u + q) * NPART + comp];
            }
            red2[comp * 16u + part] = s;
        }
        workgroupBarrier();
        if (lid < NPART) {
            var s = 0.0;
            for (var q = 0u; q < 16u; q = q + 1u) {
                s = s + red2[lid * 16u + q];
            }
            if (lid < 4u) {
                part0[slot][lid] = s;
            } else if (lid < 8u) {
                part1[slot][lid - 4u] = s;
            } else {
                part2[slot][lid - 8u] = s;
            }
        }
    }
}
