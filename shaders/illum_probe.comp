// Test/debug probe: evaluates illumination.glsl's lookups at given points.
#include "illumination.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 2) readonly buffer Points { vec4 points[]; };
layout(std430, binding = 3) writeonly buffer Values { vec4 values[]; };  // 2 per point
uniform uint u_count;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= u_count) return;
    vec3 p = points[i].xyz;
    vec4 a = vec4(0.0), b = vec4(0.0);
#ifdef HAS_LAO
    a.rgb = ambient_at(p);
#endif
#ifdef HAS_SHADOW
    a.w = shadow_at(p);
#endif
#ifdef HAS_SCATTER
    b.x = scatter_at(p);
#endif
    values[2u * i] = a;
    values[2u * i + 1u] = b;
}
