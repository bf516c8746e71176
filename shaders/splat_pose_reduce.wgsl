// Backward step 3: sum the per-Gaussian pose gradients in a fixed order (thread l sums
// Gaussians l, l + 256, ... in order, then a fixed shared-memory tree), one workgroup.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> pose_parts: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> pose_out: array<vec4<f32>>;

var<workgroup> st: array<vec4<f32>, 256>;
var<workgroup> sr: array<vec4<f32>, 256>;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32) {
    var a = vec4<f32>(0.0);
    var b = vec4<f32>(0.0);
    for (var i = lid; i < cam.counts.x; i = i + 256u) {
        a = a + pose_parts[2u * i];
        b = b + pose_parts[2u * i + 1u];
    }
    st[lid] = a;
    sr[lid] = b;
    for (var s = 128u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) {
            st[lid] = st[lid] + st[lid + s];
            sr[lid] = sr[lid] + sr[lid + s];
        }
    }
    workgroupBarrier();
    if (lid == 0u) {
        pose_out[0] = st[0];
        pose_out[1] = sr[0];
    }
}
