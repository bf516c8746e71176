// Exclusive prefix sum of u32 in blocks of 512 (256 threads, 2 elements each), as two entry
// points: `scan_blocks` scans each block in place and writes its total to `sums`;
// `add_offsets` adds the scanned block totals back. The host recurses on `sums`.

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
};

@group(0) @binding(0) var<uniform> sp: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> sums: array<u32>;

var<workgroup> sh: array<u32, 512>;

@compute @workgroup_size(256)
fn scan_blocks(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.x + wid.y * nwg.x;
    let base = block * 512u;
    if (base >= sp.n) {
        return;
    }
    let i0 = base + 2u * lid;
    let i1 = i0 + 1u;
    var a = 0u;
    var b = 0u;
    if (i0 < sp.n) { a = data[i0]; }
    if (i1 < sp.n) { b = data[i1]; }
    sh[2u * lid] = a;
    sh[2u * lid + 1u] = b;
    // Blelloch up-sweep.
    var offset = 1u;
    for (var d = 256u; d > 0u; d = d >> 1u) {
        workgroupBarrier();
        if (lid < d) {
            let ai = offset * (2u * lid + 1u) - 1u;
            let bi = offset * (2u * lid + 2u) - 1u;
            sh[bi] = sh[bi] + sh[ai];
        }
        offset = offset << 1u;
    }
    workgroupBarrier();
    if (lid == 0u) {
        sums[block] = sh[511];
        sh[511] = 0u;
    }
    // Down-sweep.
    for (var d = 1u; d < 512u; d = d << 1u) {
        offset = offset >> 1u;
        workgroupBarrier();
        if (lid < d) {
            let ai = offset * (2u * lid + 1u) - 1u;
            let bi = offset * (2u * lid + 2u) - 1u;
            let tmp = sh[ai];
            sh[ai] = sh[bi];
            sh[bi] = sh[bi] + tmp;
        }
    }
    workgroupBarrier();
    if (i0 < sp.n) { data[i0] = sh[2u * lid]; }
    if (i1 < sp.n) { data[i1] = sh[2u * lid + 1u]; }
}

@compute @workgroup_size(256)
fn add_offsets(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= sp.n) {
        return;
    }
    data[i] = data[i] + sums[i / 512u];
}
