// Pre-lit volume (gpu/illumination/combine.py): per voxel, r = its value (a
// copy of the R16 volume texture) and g = SHADING_MODE's light (include/shading.glsl
// mode_light, as illum_combine.comp bakes it), divided by u_light_scale.  A camera frame of a
// converged state then reads value and light with one fetch a sample.
#include "illum_pass.glsl"
#include "illumination.glsl"
#include "shading.glsl"

layout(rg16, binding = 0) uniform writeonly image3D u_out;
uniform float u_inv_light_scale;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    float value = texelFetch(u_volume, store, 0).r;
    float light = mode_light_at(p).r * u_inv_light_scale;
    imageStore(u_out, store, vec4(value, light, 0.0, 0.0));
}
