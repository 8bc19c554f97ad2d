// The shadow volume as seen from just outside the surface each cell lies in: T'(x) =
// T(surface_point(x)) (include/illum_pass.glsl), resampled once a sweep is done
// (gpu/illumination/passes.shadow_surface).  So a lit opaque surface does not shadow itself.
#include "illum_pass.glsl"

layout(r16f, binding = 0) writeonly uniform image3D u_out;
uniform sampler3D u_shadow_in;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    imageStore(u_out, store, vec4(textureLod(u_shadow_in, surface_point(p), 0.0).r));
}
