// Bake SHADING_MODE's light (include/shading.glsl mode_light: LAO, in-scattering
// and the direct light through the shadow volume) into one atlas with the layout
// of the LAO/scattering atlas (see gpu/illumination/combine.py).
#include "illum_pass.glsl"
#include "illumination.glsl"
#include "shading.glsl"

#ifndef COMBINE_FORMAT
#define COMBINE_FORMAT r16f
#endif
layout(COMBINE_FORMAT, binding = 0) uniform writeonly image3D u_out;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    imageStore(u_out, store, vec4(mode_light_at(p), 1.0));
}
