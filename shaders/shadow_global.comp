// Local piecewise integration, pass 2: global transmittance to the light by
// summing the segment volume (pass 1) every u_seg_mm along the light ray
// until the volume boundary: about L/l trilinear fetches instead of L/step.
#include "illum_pass.glsl"

layout(r16f, binding = 0) uniform image3D u_out;
uniform sampler3D u_segments;
uniform vec3 u_light;
uniform float u_seg_mm;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    int n = min(65536, int(ceil(exit_distance(p, u_light) / u_seg_mm)));
    vec3 d = u_light * (u_seg_mm / u_extent_mm);
    float tau = 0.0;
    for (int j = 0; j < n; ++j) tau += textureLod(u_segments, p + d * float(j), 0.0).r;
    imageStore(u_out, store, vec4(exp(-tau)));
}
