// The shadow term (gpu/illumination/terms.py Shadow).
//   HAS_SHADOW  float shadow_at(vec3 p_tex)  transmittance to the light
#if defined(HAS_SHADOW) && defined(SHADOW_EXACT)
// Reference renders only (gpu.renderer.Renderer(exact_shadows=True), bench/quality.py): the
// transmittance marched from p_tex to the volume box along the light at u_shadow_step_mm,
// the TF's extinction post-classified per sample.  No shadow volume, no grid bias; far too
// slow for frames.
// Marched from the sample's surface_point, as the shadow volume is resampled
// (include/surface.glsl), so that the reference has the product's model of a surface.
uniform vec3 u_shadow_light_mm;     // unit vector towards the light
uniform float u_shadow_step_mm;
float surface_sigma(vec3 q) { return inside_tex(q) ? tf_lookup(sample_value(q)).a : 0.0; }
#include "surface.glsl"
float shadow_at(vec3 p_tex) {
    p_tex = surface_point(p_tex);
    vec3 d_tex = u_shadow_light_mm / u_extent_mm;
    float len = 1e30;
    for (int i = 0; i < 3; ++i) {
        if (d_tex[i] > 1e-12) len = min(len, (1.0 - p_tex[i]) / d_tex[i]);
        else if (d_tex[i] < -1e-12) len = min(len, -p_tex[i] / d_tex[i]);
    }
    len = max(len, 0.0);
    int n = int(ceil(len / u_shadow_step_mm));
    vec3 step_tex = d_tex * (len / max(float(n), 1.0));
    vec3 q = p_tex + 0.5 * step_tex;
    float tau = 0.0;
    for (int k = 0; k < n && tau < 12.0; ++k) { tau += tf_lookup(sample_value(q)).a; q += step_tex; }
    return exp(-tau * len / max(float(n), 1.0));
}
#elif defined(HAS_SHADOW)
uniform sampler3D u_shadow_volume;  // dense, covers the volume box
// Shadow bias: the lookup is moved this far towards the light (texture units;
// IlluminationCache(shadow_bias_cells=..) shadow cells), so that a surface is
// not darkened by the coarse shadow cell it shares with the material behind it.
uniform vec3 u_shadow_offset_tex;
float shadow_at(vec3 p_tex) { return textureLod(u_shadow_volume, p_tex + u_shadow_offset_tex, 0.0).r; }
#endif
