// Forward step 3: bitonic sort of (tile, depth bits, slot) triples, ascending. The slot makes
// every key unique, so the order is total and the result is the stable (tile, depth, Gaussian)
// order, identical on every run. `sort_global` does one compare-exchange step (k, j) over the
// padded power-of-two array; `sort_local` does all steps j <= 256 of one k inside a workgroup
// of 512 elements in shared memory.

struct SortParams {
    k: u32,
    j: u32,
    n: u32,
    pad: u32,
};

@group(0) @binding(0) var<uniform> sp: SortParams;
@group(0) @binding(1) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> vals: array<u32>;

fn less(ka: vec2<u32>, va: u32, kb: vec2<u32>, vb: u32) -> bool {
    if (ka.x != kb.x) { return ka.x < kb.x; }
    if (ka.y != kb.y) { return ka.y < kb.y; }
    return va < vb;
}

@compute @workgroup_size(256)
fn sort_global(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    // One thread per pair: t enumerates the lower index of each pair.
    let t = gid.x + gid.y * nwg.x * 256u;
    if (t >= sp.n / 2u) {
        return;
    }
    let j = sp.j;
    let i = (t / j) * 2u * j + (t % j);
    let l = i + j;
    let asc = (i & sp.k) == 0u;
    let ki = keys[i];
    let kl = keys[l];
    let vi = vals[i];
    let vl = vals[l];
    let swap = select(less(ki, vi, kl, vl), less(kl, vl, ki, vi), asc);
    if (swap) {
        keys[i] = kl;
        keys[l] = ki;
        vals[i] = vl;
        vals[l] = vi;
    }
}

var<workgroup> sk: array<vec2<u32>, 512>;
var<workgroup> sv: array<u32, 512>;

@compute @workgroup_size(256)
fn sort_local(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.x + wid.y * nwg.x;
    let base = block * 512u;
    if (base >= sp.n) {
        return;
    }
    sk[lid] = keys[base + lid];
    sv[lid] = vals[base + lid];
    sk[lid + 256u] = keys[base + lid + 256u];
    sv[lid + 256u] = vals[base + lid + 256u];
    for (var j = sp.j; j > 0u; j = j >> 1u) {
        workgroupBarrier();
        let i = (lid / j) * 2u * j + (lid % j);
        let l = i + j;
        let asc = ((base + i) & sp.k) == 0u;
        let ki = sk[i];
        let kl = sk[l];
        let vi = sv[i];
        let vl = sv[l];
        let swap = select(less(ki, vi, kl, vl), less(kl, vl, ki, vi), asc);
        if (swap) {
            sk[i] = kl;
            sk[l] = ki;
            sv[i] = vl;
            sv[l] = vi;
        }
    }
    workgroupBarrier();
    keys[base + lid] = sk[lid];
    vals[base + lid] = sv[lid];
    keys[base + lid + 256u] = sk[lid + 256u];
    vals[base + lid + 256u] = sv[lid + 256u];
}
