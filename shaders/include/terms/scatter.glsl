// The in-scattering term (gpu/illumination/terms.py Scatter): its light on the block atlas.
//   HAS_SCATTER  float scatter_at(vec3 p_tex)  in-scattered global light (needs HAS_SHADOW)
#if defined(HAS_SCATTER) && !defined(HAS_SHADOW)
#error "HAS_SCATTER needs HAS_SHADOW"
#endif
// scatter_at reads shadow_at in empty blocks
#include "include/terms/shadow.glsl"

#ifdef HAS_SCATTER
uniform sampler3D u_scatter_atlas;
float scatter_at(vec3 p_tex) {
    vec3 a;
    if (!illum_atlas_coord(p_tex, a)) return shadow_at(p_tex);
    return textureLod(u_scatter_atlas, a, 0.0).r;
}
#endif
