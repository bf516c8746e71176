// Forward step 1: per Gaussian, project to the image, build the EWA conic, the RaDe-GS ray-plane
// parameters and count the 16x16 tiles it touches. Culled Gaussians get count 0.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> gauss: array<GaussIn>;
@group(0) @binding(2) var<storage, read_write> proj: array<Proj>;
@group(0) @binding(3) var<storage, read_write> rects: array<vec4<u32>>;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= cam.counts.x) {
        return;
    }
    let o = project_full(cam, gauss[i]);
    var p: Proj;
    p.p0 = vec4<f32>(0.0);
    p.p1 = vec4<f32>(0.0);
    p.p2 = vec4<f32>(0.0);
    p.p3 = vec4<f32>(0.0);
    var rect = vec4<u32>(0u);
    var n = 0u;
    if (o.valid) {
        rect = tile_rect(cam, o.mean2d, o.radius);
        n = (rect.z - rect.x) * (rect.w - rect.y);
        p.p0 = vec4<f32>(o.mean2d, o.t.z, o.opacity);
        p.p1 = vec4<f32>(o.conic, o.dist);
        p.p2 = vec4<f32>(o.color, o.radius);
        p.p3 = vec4<f32>(o.rho, 0.0, 0.0);
    }
    proj[i] = p;
    rects[i] = rect;
    counts[i] = n;
}
