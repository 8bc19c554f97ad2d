// Pre-classification for the illumination passes: the TF's extinction sigma
// (1/mm) at every voxel, stored R16F (gpu/illumination/passes.sigma_volume).
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
#include "volume.glsl"
layout(r16f, binding = 0) writeonly uniform image3D u_out;
uniform ivec3 u_size;

void main() {
    ivec3 p = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(p, u_size))) return;
    imageStore(u_out, p, vec4(tf_lookup(texelFetch(u_volume, p, 0).r).a));
}
