// Normals from the rendered z-depth (spec 10.6, in this crate's pixel convention): back-project
// P(x, y) = Z (x - cx) / fx, (y - cy) / fy, 1), n = normalize((P[y+1,x] - P[y-1,x]) x
// (P[y,x+1] - P[y,x-1])), camera frame; zero on the border and where a neighbour has no depth.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read_write> normal: array<f32>;

fn backproject(x: u32, y: u32) -> vec4<f32> {
    let z = depth[y * cam.size.x + x];
    let p = vec3<f32>((f32(x) - cam.intr.z) / cam.intr.x, (f32(y) - cam.intr.w) / cam.intr.y, 1.0) * z;
    return vec4<f32>(p, z);
}

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    let w = cam.size.x;
    let h = cam.size.y;
    if (x >= w || y >= h) {
        return;
    }
    let idx = y * w + x;
    var n = vec3<f32>(0.0);
    if (x > 0u && y > 0u && x + 1u < w && y + 1u < h) {
        let up = backproject(x, y - 1u);
        let dn = backproject(x, y + 1u);
        let lf = backproject(x - 1u, y);
        let rt = backproject(x + 1u, y);
        if (up.w > 0.0 && dn.w > 0.0 && lf.w > 0.0 && rt.w > 0.0) {
            let c = cross(dn.xyz - up.xyz, rt.xyz - lf.xyz);
            let l = length(c);
            if (l > 1e-20 && is_finite_f(l)) {
                n = c / l;
            }
        }
    }
    normal[3u * idx] = n.x;
    normal[3u * idx + 1u] = n.y;
    normal[3u * idx + 2u] = n.z;
}
