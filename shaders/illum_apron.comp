// Fill the one-cell apron of every atlas block from its neighbours (after each refinement step
// of an atlas pass; gpu/illumination/layout.py describes the rule): an apron cell's position
// lies in the neighbour block k + dn (dn per axis: -1 at cell 0, +1 at cell n + 1, 0 inside).
// A neighbour at the same strides holds that position as its interior cell l - dn * n: copied,
// exact.  A neighbour at other strides (another level of detail) is read there, trilinearly
// from its interior cells (clamped to them): so both sides of the face between two levels
// interpolate towards the other's light and meet, where a copy of the block's own border cell
// drew a seam along the face.  Empty or outside the volume: the own nearest interior cell
// clamp(l, 1, n) is copied (constant extrapolation over half a cell).  Reads interior cells
// only, writes apron cells only: no race.
#include "illum_pass.glsl"
#ifndef APRON_FORMAT
#define APRON_FORMAT r16f
#endif
layout(APRON_FORMAT, binding = 0) uniform image3D u_field;
uniform usampler3D u_index;  // the layout's block index: atlas offset xyz, stride code (0 = empty)
uniform float u_block;       // block edge B in voxels

// The neighbour's light at voxel-centre position pos, from its interior cells (offset `at`,
// strides s, B / s cells an axis; cell l's centre at kb B + (l - 1/2) s).
vec4 neighbour_at(ivec3 at, ivec3 kb, vec3 s, vec3 pos) {
    vec3 n = vec3(u_block) / s;
    vec3 c = clamp((pos - vec3(kb) * u_block) / s + 0.5, vec3(1.0), n);
    ivec3 c0 = min(ivec3(floor(c)), ivec3(n) - 1);
    vec3 f = c - vec3(c0);
    vec4 v = vec4(0.0);
    for (int dz = 0; dz < 2; ++dz)
        for (int dy = 0; dy < 2; ++dy)
            for (int dx = 0; dx < 2; ++dx) {
                vec3 w = mix(1.0 - f, f, vec3(dx, dy, dz));
                v += (w.x * w.y * w.z) * imageLoad(u_field, at + c0 + ivec3(dx, dy, dz));
            }
    return v;
}

void main() {
    Target t; ivec3 l;
    if (!apron_item(t, l)) return;
    ivec3 e = u_cells, n = e - 2;
    // the target's origin is the apron cell's centre, k B - s / 2
    ivec3 k = ivec3(floor((t.origin + 0.5 * t.stride) / u_block + 0.5));
    ivec3 dn = ivec3(equal(l, e - 1)) - ivec3(equal(l, ivec3(0)));
    ivec3 src = t.offset.xyz + clamp(l, ivec3(1), n);
    ivec3 kb = k + dn;
    if (all(greaterThanEqual(kb, ivec3(0))) && all(lessThan(kb, textureSize(u_index, 0)))) {
        uvec4 nb = texelFetch(u_index, kb, 0);
        if (nb.w == t.stride_code) {
            src = ivec3(nb.xyz) + l - dn * n;
        } else if (nb.w != 0u) {
            vec3 pos = t.origin + vec3(l) * t.stride;
            imageStore(u_field, t.offset.xyz + l, neighbour_at(ivec3(nb.xyz), kb, lod_stride(nb.w), pos));
            return;
        }
    }
    imageStore(u_field, t.offset.xyz + l, imageLoad(u_field, src));
}
