// Microbenchmark (bench/sampling_rate.py): bare trilinear 3D-texture sampling.
// Each invocation marches u_samples steps of u_step_tex from its grid point
// along u_dir (coherent, like the illumination passes) and writes the sum so
// nothing is optimised away.  WITH_TF also passes every sample through the TF
// table (value + TF lookup = what one illumination-pass sample costs).
#include "volume.glsl"
layout(local_size_x = 64) in;
layout(r32f, binding = 0) uniform writeonly image3D u_out;
uniform ivec3 u_dims;
uniform int u_samples;
uniform vec3 u_step_tex;

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint n = uint(u_dims.x * u_dims.y * u_dims.z);
    if (i >= n) return;
    ivec3 c = ivec3(int(i % uint(u_dims.x)), int((i / uint(u_dims.x)) % uint(u_dims.y)),
                    int(i / uint(u_dims.x * u_dims.y)));
    vec3 p = (vec3(c) + 0.5) / vec3(u_dims);
    float acc = 0.0;
    for (int k = 0; k < u_samples; ++k) {
#ifdef WITH_TF
        acc += sigma_at(p);
#else
        acc += sample_value(p);
#endif
        p += u_step_tex;
    }
    imageStore(u_out, c, vec4(acc));
}
