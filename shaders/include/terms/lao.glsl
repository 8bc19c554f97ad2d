// The LAO term (gpu/illumination/terms.py LAO): its light on the block atlas.
//   HAS_LAO  vec3 ambient_at(vec3 p_tex)  LAO light (rgb; 1.0 in empty blocks)
//   LAO_RGB  the LAO atlas is RGBA16F (LAO with emission), else R16F grey
#ifdef HAS_LAO
uniform sampler3D u_lao_atlas;
vec3 ambient_at(vec3 p_tex) {
    vec3 a;
    if (!illum_atlas_coord(p_tex, a)) return vec3(1.0);
#ifdef LAO_RGB
    return textureLod(u_lao_atlas, a, 0.0).rgb;
#else
    return vec3(textureLod(u_lao_atlas, a, 0.0).r);
#endif
}
#endif
