// Local piecewise integration, pass 1: optical depth of each shadow-grid
// point's segment of length u_seg_mm towards the light (clipped at the volume
// boundary), sampled at the full volume resolution.
#include "illum_pass.glsl"

layout(r32f, binding = 0) uniform image3D u_out;
uniform vec3 u_light;     // unit vector towards the light (mm frame)
uniform float u_seg_mm;
uniform float u_step_mm;  // sampling step along the segment

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    float len = min(u_seg_mm, exit_distance(p, u_light));
    int n = max(1, int(ceil(len / u_step_mm)));
    imageStore(u_out, store, vec4(optical_depth(p, u_light, len, n)));
}
