// Precomputed gradient texture: central differences in millimetres of the
// normalised value, encoded as xyz = unit normal * 0.5 + 0.5 (pointing from
// dense to less dense, i.e. -grad) and w = |grad| * u_magnitude_scale.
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
layout(rgba8, binding = 0) writeonly uniform image3D u_gradient;
layout(std430, binding = 0) readonly buffer Blocks { ivec4 block_origin[]; };

const int GZ = BLOCK / LZ;  // work groups along z per block

void main() {
    ivec3 group = ivec3(gl_WorkGroupID);
    int block = u_first_block + group.z / GZ;
    ivec3 in_block = ivec3(LX, LY, LZ) * ivec3(group.x, group.y, group.z % GZ) + ivec3(gl_LocalInvocationID);
    ivec3 p = block_origin[block].xyz + in_block;
    if (any(greaterThanEqual(p, u_volume_size))) return;
    vec3 g = voxel_gradient(p, u_volume_size, u_spacing_mm);
    float m = length(g);
    vec3 n = m > 1e-9 ? -g / m : vec3(0.0);
    imageStore(u_gradient, p, vec4(n * 0.5 + 0.5, clamp(m * u_magnitude_scale, 0.0, 1.0)));
}
