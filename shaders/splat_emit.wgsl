// Forward step 2: every Gaussian writes one (tile, depth) key per touched tile at its scanned
// offset, row-major over its tile rectangle. The payload is the emission slot; `slot_gauss`
// maps a slot back to its Gaussian. Slots of one Gaussian are contiguous (the backward pass
// reduces its per-tile partials in slot order).

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> proj: array<Proj>;
@group(0) @binding(2) var<storage, read> rects: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> vals: array<u32>;
@group(0) @binding(6) var<storage, read_write> slot_gauss: array<u32>;

@compute @workgroup_size(256)
fn emit(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = gid.x + gid.y * nwg.x * 256u;
    if (g >= cam.counts.x) {
        return;
    }
    let r = rects[g];
    let depth_bits = bitcast<u32>(proj[g].p0.z);
    var slot = offsets[g];
    for (var ty = r.y; ty < r.w; ty = ty + 1u) {
        for (var tx = r.x; tx < r.z; tx = tx + 1u) {
            keys[slot] = vec2<u32>(ty * cam.size.z + tx, depth_bits);
            vals[slot] = slot;
            slot_gauss[slot] = g;
            slot = slot + 1u;
        }
    }
}
