// Cached illumination lookups for the ray caster (and any other consumer).
// One lookup a term, compiled under the term's define: each term class of
// gpu/illumination/terms.py names its `define` and `lookup` here and its bind()
// sets the lookup's uniforms (tests/test_terms.py checks the two agree).
// Variant defines (IlluminationState.defines(), each term's defines()):
//   HAS_LAO      vec3  ambient_at(vec3 p_tex)  LAO light (rgb; 1.0 in empty blocks)
//   LAO_RGB      the LAO atlas is RGBA16F (LAO with emission), else R16F grey
//   HAS_SHADOW   float shadow_at(vec3 p_tex)   transmittance to the light
//   HAS_SCATTER  float scatter_at(vec3 p_tex)  in-scattered global light (needs HAS_SHADOW)
//   HAS_ILLUM_ATLAS  the block atlas's index and illum_atlas_coord() (with LAO, scattering)
// p_tex is the volume's texture coordinate ([0,1]^3, voxel centres at (i+0.5)/n).
// LAO and scattering live in a block atlas (flat blocking): the index texture
// gives, per block of u_illum_block voxels, the atlas cell offset and the
// per-axis strides (lod.glsl; 0 = empty block).  Each atlas block has a one-cell apron
// copied from its neighbours (gpu/illumination/layout.py), so trilinear
// filtering inside a block is exact where the neighbour has the same stride
// and holds the block's own border value next to empty or coarser blocks.
#if defined(HAS_SCATTER) && !defined(HAS_SHADOW)
#error "HAS_SCATTER needs HAS_SHADOW"
#endif
#include "volume.glsl"
#include "lod.glsl"

#ifdef HAS_ILLUM_ATLAS  // the state has the block atlas (its layout part: a term stored on it)
uniform usampler3D u_illum_index;   // (bx, by, bz) RGBA16UI: atlas offset xyz, stride code (lod.glsl)
uniform vec3 u_illum_voxels;        // volume dims (nx, ny, nz)
uniform float u_illum_block;        // block edge B in voxels
uniform vec3 u_illum_atlas_size;    // atlas texture dims

// false in an empty block; else the atlas texture coordinate of p_tex.
bool illum_atlas_coord(vec3 p_tex, out vec3 a_tex) {
    vec3 v = clamp(p_tex, 0.0, 1.0) * u_illum_voxels;  // voxel-centre units
    ivec3 grid = textureSize(u_illum_index, 0);
    ivec3 b = clamp(ivec3(floor(v / u_illum_block)), ivec3(0), grid - 1);
    uvec4 e = texelFetch(u_illum_index, b, 0);
    if (e.w == 0u) { a_tex = vec3(0.0); return false; }
    vec3 cell = vec3(e.xyz) + (v - vec3(b) * u_illum_block) / lod_stride(e.w) + 1.0;
    a_tex = cell / u_illum_atlas_size;
    return true;
}
#endif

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

#ifdef HAS_SCATTER
uniform sampler3D u_scatter_atlas;
float scatter_at(vec3 p_tex) {
    vec3 a;
    if (!illum_atlas_coord(p_tex, a)) return shadow_at(p_tex);
    return textureLod(u_scatter_atlas, a, 0.0).r;
}
#endif

#ifdef HAS_COMBINED
// The light of a mode's illumination terms, combined with the frame's
// intensities by illum_combine.comp into one atlas (gpu/illumination/combine.py):
// one lookup per sample instead of one per term.  False in an empty block.
uniform sampler3D u_combined_atlas;
bool combined_at(vec3 p_tex, out vec3 light) {
    vec3 a;
    if (!illum_atlas_coord(p_tex, a)) { light = vec3(0.0); return false; }
#ifdef LAO_RGB
    light = textureLod(u_combined_atlas, a, 0.0).rgb;
#else
    light = vec3(textureLod(u_combined_atlas, a, 0.0).r);
#endif
    return true;
}
#endif
