// Forward step 4: [start, end) of every tile in the sorted key list. The host clears `ranges`
// first, so tiles without Gaussians read (0, 0).

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> keys: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> ranges: array<vec2<u32>>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    let n = cam.counts.y;
    if (i >= n) {
        return;
    }
    let tile = keys[i].x;
    if (i == 0u || keys[i - 1u].x != tile) {
        ranges[tile].x = i;
    }
    if (i + 1u == n || keys[i + 1u].x != tile) {
        ranges[tile].y = i + 1u;
    }
}
