// Forward step 5: one workgroup per 16x16 tile, one thread per pixel, front-to-back alpha
// blending of the tile's depth-sorted Gaussians (spec 10.4): alpha = min(alpha_max, o exp(power)),
// skipped below alpha_min, the pixel stops before a Gaussian that would take the transmittance
// below transmittance_min (RenderOptions, defaults 0.99, 1/255, 1e-4). Outputs colour (plus
// T_final times the background), RaDe-GS z-depth normalised by the accumulated
// alpha, accumulated alpha, and for the backward pass the final transmittance and the end of
// the blended range in the sorted list.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> proj: array<Proj>;
@group(0) @binding(2) var<storage, read> vals: array<u32>;
@group(0) @binding(3) var<storage, read> slot_gauss: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> out_color: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_alpha: array<f32>;
@group(0) @binding(8) var<storage, read_write> out_tfinal: array<f32>;
@group(0) @binding(9) var<storage, read_write> out_last: array<u32>;

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let px = wid.x * TILE + lid.x;
    let py = wid.y * TILE + lid.y;
    if (px >= cam.size.x || py >= cam.size.y) {
        return;
    }
    let tile = wid.y * cam.size.z + wid.x;
    let range = ranges[tile];
    let pix = vec2<f32>(f32(px), f32(py));
    var t_acc = 1.0;
    var c = vec3<f32>(0.0);
    var a_acc = 0.0;
    var d_acc = 0.0;
    var last = range.x;
    for (var i = range.x; i < range.y; i = i + 1u) {
        let g = slot_gauss[vals[i]];
        let p = proj[g];
        let d = p.p0.xy - pix;
        let al = splat_alpha(p.p1.xyz, p.p0.w, d, cam.opts.y, cam.opts.z);
        let alpha = al.x;
        if (alpha == 0.0) {
            continue;
        }
        let t_next = t_acc * (1.0 - alpha);
        if (t_next < cam.opts.w) {
            break;
        }
        let w = alpha * t_acc;
        c = c + p.p2.xyz * w;
        a_acc = a_acc + w;
        d_acc = d_acc + (p.p1.w + dot(p.p3.xy, d)) * w;
        t_acc = t_next;
        last = i + 1u;
    }
    let idx = py * cam.size.x + px;
    c = c + t_acc * cam.bg.xyz;
    out_color[3u * idx] = c.x;
    out_color[3u * idx + 1u] = c.y;
    out_color[3u * idx + 2u] = c.z;
    var depth = 0.0;
    if (a_acc > 0.0) {
        depth = d_acc / (ray_len(cam, pix) * a_acc);
    }
    out_depth[idx] = depth;
    out_alpha[idx] = a_acc;
    out_tfinal[idx] = t_acc;
    out_last[idx] = last;
}
