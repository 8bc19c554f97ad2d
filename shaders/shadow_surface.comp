// The shadow volume as seen from just outside the surface each cell lies in: T'(x) =
// T(surface_point(x)) (include/surface.glsl), resampled once a sweep is done
// (gpu/illumination/passes.shadow_surface).  So a lit opaque surface does not shadow itself.
// The move to the surface point depends on the TF and the grid, not on the light: SHIFT_RECORD
// computes it and stores it (u_shift_out) as well, later light changes read it back
// (SURFACE_SHIFT, include/illum_pass.glsl shifted(): one texel instead of seven extinction values).
#include "illum_pass.glsl"

layout(r16f, binding = 0) writeonly uniform image3D u_out;
uniform sampler3D u_shadow_in;
#ifdef SHIFT_RECORD
layout(rgba16f, binding = 1) writeonly uniform image3D u_shift_out;
uniform usampler3D u_occupancy;  // per skip block: distance in blocks to the nearest occupied one
uniform ivec3 u_volume_size;
uniform int u_block;
#endif

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
#ifdef SHIFT_RECORD
    // Two skip blocks or more from anything visible no surface is within reach: one fetch
    // instead of surface_point's 7 to 34 (most of a head's box is air).
    ivec3 b = ivec3(clamp(p, 0.0, 0.99999) * vec3(u_volume_size)) / u_block;
    bool far = texelFetch(u_occupancy, b, 0).r >= 2u;
    vec3 move = far ? vec3(0.0) : surface_point(p) - p;
    // rounded to the stored half floats, so that reading the move back gives the same shadow
    move = vec3(unpackHalf2x16(packHalf2x16(move.xy)), unpackHalf2x16(packHalf2x16(vec2(move.z, 0.0))).x);
    imageStore(u_shift_out, store, vec4(move, 0.0));
    vec3 q = p + move;
#else
    vec3 q = shifted(store, p);
#endif
    imageStore(u_out, store, vec4(textureLod(u_shadow_in, q, 0.0).r));
}
