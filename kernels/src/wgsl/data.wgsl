// Data movement and elementwise ops over the plan's one buffer (f32 values as u32 bits).
// One invocation per output element; 2-D dispatch (x wraps at 65535 workgroups).

const WG: u32 = 256u;

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;

fn ld(i: u32) -> f32 { return bitcast<f32>(mem[i]); }
fn st(i: u32, v: f32) { mem[i] = bitcast<u32>(v); }
fn flat(gid: vec3<u32>, nwg: vec3<u32>) -> u32 { return gid.x + gid.y * nwg.x * WG; }

// y = a + b, n elements.
struct AddParams { n: u32, a_off: u32, b_off: u32, y_off: u32 }
@group(0) @binding(1) var<uniform> add_p: AddParams;

@compute @workgroup_size(WG)
fn add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat(gid, nwg);
    if (i >= add_p.n) { return; }
    st(add_p.y_off + i, ld(add_p.a_off + i) + ld(add_p.b_off + i));
}

// y[r, j] = x[r, j] + row[j], n = rows · d elements.
struct AddRowParams { n: u32, d: u32, x_off: u32, row_off: u32, y_off: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(1) var<uniform> add_row_p: AddRowParams;

@compute @workgroup_size(WG)
fn add_row(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat(gid, nwg);
    if (i >= add_row_p.n) { return; }
    st(add_row_p.y_off + i, ld(add_row_p.x_off + i) + ld(add_row_p.row_off + i % add_row_p.d));
}

// y[i] = x[i], n words (Concat: one copy per part at its offset; Slice: x_off + start).
struct CopyParams { n: u32, x_off: u32, y_off: u32, _p0: u32 }
@group(0) @binding(1) var<uniform> copy_p: CopyParams;

@compute @workgroup_size(WG)
fn copy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat(gid, nwg);
    if (i >= copy_p.n) { return; }
    mem[copy_p.y_off + i] = mem[copy_p.x_off + i];
}

// y [cols, rows] = xᵀ, x [rows, cols]; one invocation per output element (writes in order).
struct TransposeParams { rows: u32, cols: u32, x_off: u32, y_off: u32 }
@group(0) @binding(1) var<uniform> transpose_p: TransposeParams;

@compute @workgroup_size(WG)
fn transpose(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = flat(gid, nwg);
    let rows = transpose_p.rows;
    if (o >= rows * transpose_p.cols) { return; }
    let r = o % rows;
    let c = o / rows;
    mem[transpose_p.y_off + o] = mem[transpose_p.x_off + r * transpose_p.cols + c];
}
