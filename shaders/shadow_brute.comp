// Reference for the shadow volume: the whole path to the volume boundary
// integrated at the sampling step (equal steps, midpoint rule).
#include "illum_pass.glsl"

layout(r16f, binding = 0) uniform image3D u_out;
uniform vec3 u_light;
uniform float u_step_mm;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    float len = exit_distance(p, u_light);
    int n = max(1, int(ceil(len / u_step_mm)));
    imageStore(u_out, store, vec4(exp(-optical_depth(p, u_light, len, n))));
}
