// Microbenchmark (bench/sampling_rate.py): bare trilinear 3D-texture sampling.
// Each invocation marches u_samples steps of u_step_tex from its grid point
// (coherent, like the illumination passes and the rays of neighbouring pixels) and writes the
// sum so nothing is optimised away.  WITH_TF also passes every sample through the TF table
// (value + TF lookup = what one illumination-pass sample costs).  CHANNELS 4 sums every
// component of an RGBA texture (so none of them can be left unread).  LX, LY, LZ: the work
// group's shape over the grid (x fastest).
#include "volume.glsl"
#ifndef LX
#define LX 64
#define LY 1
#define LZ 1
#endif
#ifndef CHANNELS
#define CHANNELS 1
#endif
layout(local_size_x = LX, local_size_y = LY, local_size_z = LZ) in;
layout(r32f, binding = 0) uniform writeonly image3D u_out;
uniform ivec3 u_dims;
uniform int u_samples;
uniform vec3 u_step_tex;

void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, u_dims))) return;
    vec3 p = (vec3(c) + 0.5) / vec3(u_dims);
    float acc = 0.0;
    for (int k = 0; k < u_samples; ++k) {
#ifdef WITH_TF
        acc += sigma_at(p);
#elif CHANNELS == 4
        acc += dot(texture(u_volume, p), vec4(1.0));
#else
        acc += sample_value(p);
#endif
        p += u_step_tex;
    }
    imageStore(u_out, c, vec4(acc));
}
