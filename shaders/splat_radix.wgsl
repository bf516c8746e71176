// Forward step 3: stable LSD radix sort of the (tile, depth bits) keys with their emission-slot
// payloads, 8 bits per pass (depth bits 0-31, then tile bits 0-15: six passes). Stable passes
// keep equal keys in emission order, so the result is the (tile, depth, slot) order, identical
// on every run and to the CPU binning. Per pass: `radix_count` writes every block's digit
// histogram, digit-major (`hist[d * n_blocks + block]`); the host scans it (exclusive); then
// `radix_scatter` moves every element to its digit's offset for its block plus its rank among
// the block's earlier elements of the same digit. The histogram counts use integer workgroup
// atomics (their totals do not depend on the order); nothing else is atomic.

struct RadixParams {
    // Element count.
    n: u32,
    // Which key word (0: x = tile, 1: y = depth bits) and the bit shift of this pass's digit.
    word: u32,
    shift: u32,
    // Blocks of 256 elements.
    n_blocks: u32,
};

@group(0) @binding(0) var<uniform> rp: RadixParams;
@group(0) @binding(1) var<storage, read> keys_in: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> vals_in: array<u32>;
@group(0) @binding(3) var<storage, read_write> hist: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> vals_out: array<u32>;

var<workgroup> counts: array<atomic<u32>, 256>;
var<workgroup> digits: array<u32, 256>;

fn digit_of(k: vec2<u32>) -> u32 {
    let w = select(k.y, k.x, rp.word == 0u);
    return (w >> rp.shift) & 255u;
}

@compute @workgroup_size(256)
fn radix_count(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.x + wid.y * nwg.x;
    if (block >= rp.n_blocks) {
        return;
    }
    atomicStore(&counts[lid], 0u);
    workgroupBarrier();
    let i = block * 256u + lid;
    if (i < rp.n) {
        atomicAdd(&counts[digit_of(keys_in[i])], 1u);
    }
    workgroupBarrier();
    hist[lid * rp.n_blocks + block] = atomicLoad(&counts[lid]);
}

@compute @workgroup_size(256)
fn radix_scatter(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.x + wid.y * nwg.x;
    if (block >= rp.n_blocks) {
        return;
    }
    let i = block * 256u + lid;
    var d = 256u;
    var k = vec2<u32>(0u, 0u);
    if (i < rp.n) {
        k = keys_in[i];
        d = digit_of(k);
    }
    digits[lid] = d;
    workgroupBarrier();
    if (i >= rp.n) {
        return;
    }
    // Stable rank: the block's earlier elements with the same digit.
    var rank = 0u;
    for (var j = 0u; j < lid; j = j + 1u) {
        rank = rank + select(0u, 1u, digits[j] == d);
    }
    let dst = hist[d * rp.n_blocks + block] + rank;
    keys_out[dst] = k;
    vals_out[dst] = vals_in[i];
}
