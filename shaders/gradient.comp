// Precomputed gradient texture (RGBA16F) of the normalised value per millimetre: xyz = -grad
// (pointing from dense to less dense, not normalised) of the value smoothed by [1 2 1] / 4
// across each difference's axis (Sobel), w = |grad| * u_magnitude_scale of the plain central
// differences (clamped to 1).  The ray caster reads it trilinearly and normalises after.  Unit
// normals in RGBA8 (before) drew concentric rings (quantised normals) and, with the plain
// differences, a voxel-scale hatching on smooth bone (BENCHMARKS.md 'Normals: hatching and rings
// in diffuse').
//
// Only the blocks a transfer function can show are computed (the shading reads the
// gradient only where a segment has opacity): the dispatch is BLOCK/LX x BLOCK/LY x
// (n * BLOCK/LZ) work groups for n blocks whose voxel origins are listed in `Blocks`,
// u_first_block onwards.  Groups are rows along x (LX = LY = 8, LZ = 1): llvmpipe runs
// neighbouring invocations in one SIMD vector, and rows keep their fetches together
// (half the time of 4x4x4 groups).
layout(local_size_x = LX, local_size_y = LY, local_size_z = LZ) in;
#include "volume.glsl"
uniform ivec3 u_volume_size;
uniform vec3 u_spacing_mm;
uniform float u_magnitude_scale;
uniform int u_first_block;
layout(rgba16f, binding = 0) writeonly uniform image3D u_gradient;
layout(std430, binding = 0) readonly buffer Blocks { ivec4 block_origin[]; };

const int GZ = BLOCK / LZ;  // work groups along z per block

// Central differences of voxel p's value, plain (`plain`, per mm) and smoothed by [1 2 1] / 4
// along the two other axes (returned: the 3x3x3 Sobel-like estimator), from the 26 neighbours
// (clamped at the faces).  (8 trilinear fetches at the cell's corners give the same and took as
// long on llvmpipe.)
vec3 smoothed_gradient(ivec3 p, ivec3 size, vec3 spacing_mm, out vec3 plain) {
    ivec3 hi = size - 1;
    vec3 g = vec3(0.0);
    plain = vec3(0.0);
    for (int dz = -1; dz <= 1; ++dz)
        for (int dy = -1; dy <= 1; ++dy)
            for (int dx = -1; dx <= 1; ++dx) {
                ivec3 d = ivec3(dx, dy, dz);
                ivec3 a = abs(d);
                if (a.x + a.y + a.z == 0) continue;
                float v = texelFetch(u_volume, clamp(p + d, ivec3(0), hi), 0).r;
                vec3 w = vec3(2 - a);  // [1 2 1] per axis
                g += vec3(d) * v * vec3(w.y * w.z, w.x * w.z, w.x * w.y);
                if (a.x + a.y + a.z == 1) plain += vec3(d) * v;
            }
    plain /= 2.0 * spacing_mm;
    return g / (32.0 * spacing_mm);
}

void main() {
    ivec3 group = ivec3(gl_WorkGroupID);
    int block = u_first_block + group.z / GZ;
    ivec3 in_block = ivec3(LX, LY, LZ) * ivec3(group.x, group.y, group.z % GZ) + ivec3(gl_LocalInvocationID);
    ivec3 p = block_origin[block].xyz + in_block;
    if (any(greaterThanEqual(p, u_volume_size))) return;
    // The magnitude (gradient opacity, the shading's weight) stays the plain central differences'.
    vec3 plain;
    vec3 g = smoothed_gradient(p, u_volume_size, u_spacing_mm, plain);
    imageStore(u_gradient, p, vec4(-g, clamp(length(plain) * u_magnitude_scale, 0.0, 1.0)));
}
