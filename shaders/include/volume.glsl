// Volume and transfer-function sampling shared by every pass.
// Naming: *_tex = normalised texture coordinates [0,1]^3 (voxel centres at
// (i+0.5)/n), *_world = millimetres in the LPS patient frame, volume centred.
uniform sampler3D u_volume;   // R16 normalised value t
uniform sampler2D u_tf;       // (N,1) rgb + extinction sigma [1/mm]
uniform vec3 u_extent_mm;     // physical size of the volume box

#ifndef SLICE_FILTER
#define SLICE_FILTER 0
#define SLICE_AXES 0
#endif

// Thick slices (RenderRequest.slice_filter; gpu/raycast.py slice_defines): along the axes in
// SLICE_AXES (bit 0 x, 1 y, 2 z) a texture is read with a cubic filter, where the linear one has a
// kink at every slice and draws terraces on a surface that crosses coarse slices at a slant.
// SLICE_FILTER 1: Catmull-Rom (interpolating, C1); 2: the cubic B-spline (C2, approximating: at a
// voxel centre it reads (v[i-1] + 4 v[i] + v[i+1]) / 6, so it also softens the ripple of slices
// coarser than an edge, and blurs).  Taps of one sign come from one linear fetch placed between two
// voxels where the linear filter gives the ratio of their weights (Sigg and Hadwiger, "Fast
// third-order texture filtering", GPU Gems 2, ch. 20): along each axis the B-spline takes 2 fetches,
// Catmull-Rom 3 (its negative outer taps at voxel centres); one axis: 2 or 3 fetches a lookup.
#if SLICE_FILTER == 1
#define SLICE_TAPS 3
#else
#define SLICE_TAPS 2
#endif
vec4 texture_filtered(sampler3D s, vec3 p_tex) {
#if SLICE_FILTER == 0 || SLICE_AXES == 0
    return texture(s, p_tex);
#else
    const bvec3 filtered = bvec3((SLICE_AXES & 1) != 0, (SLICE_AXES & 2) != 0, (SLICE_AXES & 4) != 0);
    vec3 n = vec3(textureSize(s, 0));
    vec3 x = p_tex * n - 0.5;  // voxel coordinates: voxel i's centre at i
    vec3 i = floor(x), f = x - i;
    vec3 pos[SLICE_TAPS], w[SLICE_TAPS];  // per axis: each fetch's texture coordinate and weight
#if SLICE_FILTER == 1
    vec3 w0 = f * (-0.5 + f * (1.0 - 0.5 * f)), w3 = f * f * (-0.5 + 0.5 * f);  // at voxels i-1, i+2
    vec3 w1 = 1.0 + f * f * (-2.5 + 1.5 * f);                                     // at i
    vec3 w12 = 1.0 - w0 - w3;                                                     // at i and i+1
    pos[0] = (i + 0.5 + (w12 - w1) / w12) / n;  w[0] = w12;
    pos[1] = (i - 0.5) / n;                     w[1] = w0;
    pos[2] = (i + 2.5) / n;                     w[2] = w3;
#else
    vec3 g = 1.0 - f;
    vec3 w0 = g * g * g / 6.0, w3 = f * f * f / 6.0;  // at voxels i-1 and i+2
    vec3 w1 = 2.0 / 3.0 - 0.5 * f * f * (2.0 - f);    // at i
    w[0] = w0 + w1;     pos[0] = (i - 0.5 + w1 / w[0]) / n;  // between i-1 and i
    w[1] = 1.0 - w[0];  pos[1] = (i + 1.5 + w3 / w[1]) / n;  // between i+1 and i+2
#endif
    for (int t = 0; t < SLICE_TAPS; ++t) {  // a linear axis: its first fetch at p, weight 1
        pos[t] = mix(p_tex, pos[t], filtered);
        w[t] = mix(vec3(t == 0 ? 1.0 : 0.0), w[t], filtered);
    }
    vec4 sum = vec4(0.0);
    // constant bounds (unrolled): SLICE_TAPS fetches along each filtered axis, one along the others
    for (int tz = 0; tz < ((SLICE_AXES & 4) != 0 ? SLICE_TAPS : 1); ++tz)
        for (int ty = 0; ty < ((SLICE_AXES & 2) != 0 ? SLICE_TAPS : 1); ++ty)
            for (int tx = 0; tx < ((SLICE_AXES & 1) != 0 ? SLICE_TAPS : 1); ++tx)
                sum += (w[tx].x * w[ty].y * w[tz].z) * texture(s, vec3(pos[tx].x, pos[ty].y, pos[tz].z));
    return sum;
#endif
}

float sample_value(vec3 p_tex) { return texture_filtered(u_volume, p_tex).r; }

// Table entry i holds value t_i = i/(n-1) (voxlight.transfer.table_values);
// map t so that linear filtering interpolates between entries exactly.
vec2 table_coord(vec2 t, vec2 n) { return (t * (n - 1.0) + 0.5) / n; }

// rgb colour and extinction coefficient sigma (1/mm) at normalised value t.
vec4 tf_lookup(float t) {
    return texture(u_tf, vec2(table_coord(vec2(t), vec2(float(TF_TABLE_SIZE))).x, 0.5));
}

float sigma_at(vec3 p_tex) { return tf_lookup(sample_value(p_tex)).a; }

vec3 world_to_tex(vec3 p_world) { return p_world / u_extent_mm + 0.5; }

bool inside_tex(vec3 p_tex) { return all(greaterThanEqual(p_tex, vec3(0.0))) && all(lessThanEqual(p_tex, vec3(1.0))); }
