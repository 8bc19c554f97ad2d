// Fill the one-cell apron of every atlas block by copying interior cells (after each
// refinement step of an atlas pass; gpu/illumination/layout.py describes the rule):
// an apron cell's position lies in the neighbour block k + dn (dn per axis: -1 at cell 0,
// +1 at cell n + 1, 0 inside).  A neighbour at the same strides holds that position as its
// interior cell l - dn * n: copied, exact.  Otherwise (empty, outside the volume, other
// strides) the own nearest interior cell clamp(l, 1, n) is copied: constant extrapolation
// over half a cell.  Reads interior cells only, writes apron cells only: no race.
#include "illum_pass.glsl"
#ifndef APRON_FORMAT
#define APRON_FORMAT r16f
#endif
layout(APRON_FORMAT, binding = 0) uniform image3D u_field;
uniform usampler3D u_index;  // the layout's block index: atlas offset xyz, stride code (0 = empty)
uniform float u_block;       // block edge B in voxels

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
        if (nb.w == t.stride_code) src = ivec3(nb.xyz) + l - dn * n;
    }
    imageStore(u_field, t.offset.xyz + l, imageLoad(u_field, src));
}
