// The shadow volume as seen from just outside the surface each cell lies in: T'(x) =
// T(surface_point(x)) (include/surface.glsl), resampled once a sweep is done
// (gpu/illumination/passes.shadow_surface).  So a lit opaque surface does not shadow itself.
#include "illum_pass.glsl"

layout(r16f, binding = 0) writeonly uniform image3D u_out;
uniform sampler3D u_shadow_in;
uniform usampler3D u_occupancy;  // per skip block: distance in blocks to the nearest occupied one
uniform ivec3 u_volume_size;
uniform int u_block;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    // Two skip blocks or more from anything visible no surface is within reach: one fetch
    // instead of surface_point's seven (most of a head's box is air).
    ivec3 b = ivec3(clamp(p, 0.0, 0.99999) * vec3(u_volume_size)) / u_block;
    bool far = texelFetch(u_occupancy, b, 0).r >= 2u;
    imageStore(u_out, store, vec4(textureLod(u_shadow_in, far ? p : surface_point(p), 0.0).r));
}
