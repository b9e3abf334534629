// Prelude shared by every shader (prepended at load): the per-launch uniform and small helpers.
// Per-launch scalars travel as 32-bit words in one uniform; floats are bit-cast.

struct Params {
    v: array<vec4<u32>, 16>,
}

@group(0) @binding(0) var<uniform> P: Params;

fn prm(i: u32) -> u32 {
    return P.v[i >> 2u][i & 3u];
}

fn prmf(i: u32) -> f32 {
    return bitcast<f32>(prm(i));
}

// Linear invocation index of a 1-D launch laid out as a 2-D grid (see gpu::grid_1d).
fn linear_id(gid: vec3<u32>, nwg: vec3<u32>, wg: u32) -> u32 {
    return gid.x + gid.y * nwg.x * wg;
}

// Counter-based randomness: a hash of (seed, salt, index), so a value never depends on dispatch order.
fn hash_u32(x_in: u32) -> u32 {
    var x = x_in;
    x = x ^ (x >> 16u);
    x = x * 0x7feb352du;
    x = x ^ (x >> 15u);
    x = x * 0x846ca68bu;
    x = x ^ (x >> 16u);
    return x;
}

// The (seed, salt) part of hash3, for kernels that draw many indices of one stream (hoisted out of loops).
fn random_stream(seed: u32, salt: u32) -> u32 {
    return hash_u32(hash_u32(seed) ^ salt);
}

fn hash3(seed: u32, salt: u32, index: u32) -> u32 {
    return hash_u32(random_stream(seed, salt) + index);
}

// Uniform in [0, 1) with 24 random bits: uniform01(seed, salt, i) == uniform01_in(random_stream(seed, salt), i).
fn uniform01_in(stream: u32, index: u32) -> f32 {
    return f32(hash_u32(stream + index) >> 8u) * (1.0 / 16777216.0);
}

fn uniform01(seed: u32, salt: u32, index: u32) -> f32 {
    return uniform01_in(random_stream(seed, salt), index);
}
