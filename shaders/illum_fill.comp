// Fill every cell of a layout with a constant (initial LAO = 1, shadow = 1, scatter = 0).
#include "illum_pass.glsl"
#ifndef FILL_FORMAT
#define FILL_FORMAT r16f
#endif
layout(FILL_FORMAT, binding = 0) uniform writeonly image3D u_out;
uniform vec4 u_value;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    imageStore(u_out, store, u_value);
}
