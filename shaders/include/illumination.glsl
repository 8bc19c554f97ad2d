// Cached illumination lookups for the ray caster (and any other consumer).
// One lookup a term, each in its own include/terms/<name>.glsl (every file there
// is included below, in name order; a term's file includes the terms it reads),
// compiled under the term's define: each term class of gpu/illumination/terms.py
// names its `define` and `lookup` there and its bind() sets the lookup's uniforms
// (tests/test_terms.py checks the two agree).  Here, what the terms share:
//   HAS_ILLUM_ATLAS  the block atlas's index and illum_atlas_coord() (with LAO, scattering)
//   HAS_COMBINED     combined_at(): a mode's terms baked into one atlas
// p_tex is the volume's texture coordinate ([0,1]^3, voxel centres at (i+0.5)/n).
// LAO and scattering live in a block atlas (flat blocking): the index texture
// gives, per block of u_illum_block voxels, the atlas cell offset and the
// per-axis strides (lod.glsl; 0 = empty block).  Each atlas block has a one-cell apron
// copied from its neighbours (gpu/illumination/layout.py), so trilinear
// filtering inside a block is exact where the neighbour has the same stride
// and holds the block's own border value next to empty or coarser blocks.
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

// each term's lookup (gpu/illumination/terms.py), in name order
#include "include/terms/*.glsl"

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
