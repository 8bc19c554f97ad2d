// Each cell's move to its surface point, surface_point(p) - p (include/surface.glsl), stored
// once per LAO or scattering state (gpu/illumination/passes.surface_shift): the passes then
// read one texel a cell instead of up to 34 extinction values each batch of directions.
#include "illum_pass.glsl"

layout(rgba16f, binding = 0) writeonly uniform image3D u_out;

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    imageStore(u_out, store, vec4(surface_point(p) - p, 0.0));
}
