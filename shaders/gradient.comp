// Precomputed gradient texture (RGBA16F) of the normalised value per millimetre: xyz = -grad
// (pointing from dense to less dense, not normalised) of the value smoothed by [1 2 1] / 4
// across each difference's axis (Sobel), w = |grad| * u_magnitude_scale of the plain central
// differences (clamped to 1).  The ray caster reads it trilinearly and normalises after.  Unit
// normals in RGBA8 (before) drew concentric rings (quantised normals) and, with the plain
// differences, a voxel-scale hatching on smooth bone (BENCHMARKS.md 'Normals: hatching and rings
// in diffuse').
//
// Only the blocks a transfer function can show are computed (the shading reads the
// gradient only where a segment has opacity): the dispatch is BLOCK/LX x BLOCK/(2 LY) x
// (n * BLOCK/(LZ RUN_Z)) work groups for n blocks whose voxel origins are listed in `Blocks`,
// u_first_block onwards.  Groups are rows along x (LX = 8, LY = 4, LZ = 1): llvmpipe runs
// neighbouring invocations in one SIMD vector, and rows keep their fetches together
// (half the time of 4x4x4 groups).
//
// Each invocation computes two rows along y (a group is LX x 2 LY) and runs along z through
// RUN_Z voxels, keeping the 3x4 values of the slices below, at and above them: 6 fetches a voxel
// after the first, not 26.  It sums the 26 neighbours in the same order as before, so the texture
// is byte for byte the 26-fetch one's (BENCHMARKS.md 'Gradient pass, tiled (issue 20)').
layout(local_size_x = LX, local_size_y = LY, local_size_z = LZ) in;
#include "volume.glsl"
uniform ivec3 u_volume_size;
uniform vec3 u_spacing_mm;
uniform float u_magnitude_scale;
uniform int u_first_block;
layout(rgba16f, binding = 0) writeonly uniform image3D u_gradient;
layout(std430, binding = 0) readonly buffer Blocks { ivec4 block_origin[]; };

const int GZ = BLOCK / (LZ * RUN_Z);  // work groups along z per block

// The 3 values about p along x (clamped at the faces).
vec3 row3(ivec3 p, ivec3 hi) {
    return vec3(texelFetch(u_volume, clamp(p - ivec3(1, 0, 0), ivec3(0), hi), 0).r,
                texelFetch(u_volume, clamp(p, ivec3(0), hi), 0).r,
                texelFetch(u_volume, clamp(p + ivec3(1, 0, 0), ivec3(0), hi), 0).r);
}

// The 3x4 values about (p.x, p.y) and (p.x, p.y + 1) in slice p.z: column dy + 1, component dx + 1.
mat4x3 slice4(ivec3 p, ivec3 hi) {
    return mat4x3(row3(p - ivec3(0, 1, 0), hi), row3(p, hi), row3(p + ivec3(0, 1, 0), hi), row3(p + ivec3(0, 2, 0), hi));
}
mat3 rows012(mat4x3 s) { return mat3(s[0], s[1], s[2]); }
mat3 rows123(mat4x3 s) { return mat3(s[1], s[2], s[3]); }

// Neighbour (dx, dy, dz) of value v: its term of the [1 2 1]-smoothed differences and of the plain ones.
#define W(a) float(2 - abs(a))
#define TERM(dx, dy, dz, v) \
    g += vec3(dx, dy, dz) * (v) * vec3(W(dy) * W(dz), W(dx) * W(dz), W(dx) * W(dy)); \
    if (abs(dx) + abs(dy) + abs(dz) == 1) plain += vec3(dx, dy, dz) * (v);
#define ROW(dy, dz, r) TERM(-1, dy, dz, r.x) TERM(0, dy, dz, r.y) TERM(1, dy, dz, r.z)

// Central differences of the value at the middle of the 3x3x3 values below, at and above it
// (`lo`, `mid`, `up`), plain (`plain`, per mm) and smoothed by [1 2 1] / 4 along the two other
// axes (returned: the 3x3x3 Sobel-like estimator): the 26 terms summed z, y, x from -1 up (the
// 26-fetch pass's order: byte for byte its sums).  Written out term by term: llvmpipe kept
// indexed local arrays in memory (twice the time of the 26 fetches).  (8 trilinear fetches at the
// cell's corners give the same and took as long as 26 texel fetches on llvmpipe.)
vec3 smoothed_gradient(mat3 lo, mat3 mid, mat3 up, vec3 spacing_mm, out vec3 plain) {
    vec3 g = vec3(0.0);
    plain = vec3(0.0);
    ROW(-1, -1, lo[0]) ROW(0, -1, lo[1]) ROW(1, -1, lo[2])
    ROW(-1, 0, mid[0]) TERM(-1, 0, 0, mid[1].x) TERM(1, 0, 0, mid[1].z) ROW(1, 0, mid[2])
    ROW(-1, 1, up[0]) ROW(0, 1, up[1]) ROW(1, 1, up[2])
    plain /= 2.0 * spacing_mm;
    return g / (32.0 * spacing_mm);
}

void main() {
    ivec3 group = ivec3(gl_WorkGroupID);
    int block = u_first_block + group.z / GZ;
    ivec3 run = ivec3(1, 2, RUN_Z);  // voxels an invocation computes
    ivec3 in_block = ivec3(LX, LY, LZ) * run * ivec3(group.x, group.y, group.z % GZ) + ivec3(gl_LocalInvocationID) * run;
    ivec3 p = block_origin[block].xyz + in_block;
    if (any(greaterThanEqual(p, u_volume_size))) return;
    ivec3 hi = u_volume_size - 1;
    bool second = p.y < hi.y;  // row p.y + 1 is in the volume
    mat4x3 lo = slice4(p - ivec3(0, 0, 1), hi), mid = slice4(p, hi);
    for (int k = 0; k < RUN_Z && p.z <= hi.z; ++k, ++p.z) {
        mat4x3 up = slice4(p + ivec3(0, 0, 1), hi);
        // The magnitude (gradient opacity, the shading's weight) stays the plain central differences'.
        vec3 plain;
        vec3 g = smoothed_gradient(rows012(lo), rows012(mid), rows012(up), u_spacing_mm, plain);
        imageStore(u_gradient, p, vec4(-g, clamp(length(plain) * u_magnitude_scale, 0.0, 1.0)));
        if (second) {
            g = smoothed_gradient(rows123(lo), rows123(mid), rows123(up), u_spacing_mm, plain);
            imageStore(u_gradient, p + ivec3(0, 1, 0), vec4(-g, clamp(length(plain) * u_magnitude_scale, 0.0, 1.0)));
        }
        lo = mid;
        mid = up;
    }
}
