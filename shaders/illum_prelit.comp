// Pre-lit volume (gpu/illumination/combine.py): per voxel, r = its value (a
// copy of the R16 volume texture) and g = SHADING_MODE's light, as
// illum_combine.comp bakes it (lao_diffuse: LAO), divided by u_light_scale.  A camera frame of a
// converged state then reads value and light with one fetch a sample.
#include "illum_pass.glsl"
#include "illumination.glsl"
#include "illum_light.glsl"

layout(rg16, binding = 0) uniform writeonly image3D u_out;
uniform float u_inv_light_scale;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    float value = texelFetch(u_volume, store, 0).r;
#if SHADING_MODE == 3  // lao_diffuse: the ray caster shades per sample, times LAO
    float light = ambient_at(p).r * u_inv_light_scale;
#else
    float light = (atlas_light(p) + direct_light(p)).r * u_inv_light_scale;
#endif
    imageStore(u_out, store, vec4(value, light, 0.0, 0.0));
}
