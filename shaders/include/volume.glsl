// Volume and transfer-function sampling shared by every pass.
// Naming: *_tex = normalised texture coordinates [0,1]^3 (voxel centres at
// (i+0.5)/n), *_world = millimetres in the LPS patient frame, volume centred.
uniform sampler3D u_volume;   // R16 normalised value t
uniform sampler2D u_tf;       // (N,1) rgb + extinction sigma [1/mm]
uniform vec3 u_extent_mm;     // physical size of the volume box

// Central differences of the normalised value at voxel p, per mm (a volume of `size` voxels of
// `spacing_mm`, clamped at its faces): the gradient texture's (gradient.comp) and the
// pre-classification's (classify.comp).
vec3 voxel_gradient(ivec3 p, ivec3 size, vec3 spacing_mm) {
    ivec3 hi = size - 1;
    return vec3(texelFetch(u_volume, clamp(p + ivec3(1, 0, 0), ivec3(0), hi), 0).r
                    - texelFetch(u_volume, clamp(p - ivec3(1, 0, 0), ivec3(0), hi), 0).r,
                texelFetch(u_volume, clamp(p + ivec3(0, 1, 0), ivec3(0), hi), 0).r
                    - texelFetch(u_volume, clamp(p - ivec3(0, 1, 0), ivec3(0), hi), 0).r,
                texelFetch(u_volume, clamp(p + ivec3(0, 0, 1), ivec3(0), hi), 0).r
                    - texelFetch(u_volume, clamp(p - ivec3(0, 0, 1), ivec3(0), hi), 0).r) / (2.0 * spacing_mm);
}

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
// The skip blocks' one-voxel apron (gpu/blocks.py) misses the farther outer tap, of weight at most
// 1/48 (B-spline) or 1/16 (Catmull-Rom) at a block's face: blocks are skipped by the linear reach.
#if SLICE_FILTER == 1
#define SLICE_TAPS 3
#else
#define SLICE_TAPS 2
#endif
#if SLICE_FILTER != 0 && SLICE_AXES != 0
// Along one axis at voxel coordinate x (voxel i's centre at i) of n voxels: each fetch's texture
// coordinate and weight (a third fetch of weight 0 for the B-spline).
void slice_taps(float x, float n, out vec3 pos, out vec3 w) {
    float i = floor(x), f = x - i;
#if SLICE_FILTER == 1
    float w0 = f * (-0.5 + f * (1.0 - 0.5 * f)), w3 = f * f * (-0.5 + 0.5 * f);  // at voxels i-1, i+2
    float w1 = 1.0 + f * f * (-2.5 + 1.5 * f);                                     // at i
    float w12 = 1.0 - w0 - w3;                                                     // at i and i+1
    pos = vec3(i + 0.5 + (w12 - w1) / w12, i - 0.5, i + 2.5) / n;
    w = vec3(w12, w0, w3);
#else
    float g = 1.0 - f;
    float w0 = g * g * g / 6.0, w3 = f * f * f / 6.0;  // at voxels i-1 and i+2
    float w1 = 2.0 / 3.0 - 0.5 * f * f * (2.0 - f);    // at i
    float lo = w0 + w1;                                // between i-1 and i, the rest between i+1 and i+2
    pos = vec3(i - 0.5 + w1 / lo, i + 1.5 + w3 / (1.0 - lo), 0.0) / n;
    w = vec3(lo, 1.0 - lo, 0.0);
#endif
}
#endif

vec4 texture_filtered(sampler3D s, vec3 p_tex) {
#if SLICE_FILTER == 0 || SLICE_AXES == 0
    return texture(s, p_tex);
#elif SLICE_AXES == 1 || SLICE_AXES == 2 || SLICE_AXES == 4
    // one thick axis (the usual case: the slice direction)
    const int a = SLICE_AXES == 1 ? 0 : SLICE_AXES == 2 ? 1 : 2;
    float n = float(textureSize(s, 0)[a]);
    vec3 pos, w;
    slice_taps(p_tex[a] * n - 0.5, n, pos, w);
    vec4 sum = vec4(0.0);
    for (int t = 0; t < SLICE_TAPS; ++t) {
        vec3 q = p_tex;
        q[a] = pos[t];
        sum += w[t] * texture(s, q);
    }
    return sum;
#else
    vec3 n = vec3(textureSize(s, 0)), x = p_tex * n - 0.5;
    vec3 pos[3], w[3];  // [axis]: each fetch's coordinate and weight along it
    for (int a = 0; a < 3; ++a) {
        if ((SLICE_AXES >> a & 1) != 0) slice_taps(x[a], n[a], pos[a], w[a]);
        else { pos[a] = vec3(p_tex[a]); w[a] = vec3(1.0, 0.0, 0.0); }  // linear: one fetch at p
    }
    vec4 sum = vec4(0.0);
    for (int tz = 0; tz < ((SLICE_AXES & 4) != 0 ? SLICE_TAPS : 1); ++tz)
        for (int ty = 0; ty < ((SLICE_AXES & 2) != 0 ? SLICE_TAPS : 1); ++ty)
            for (int tx = 0; tx < ((SLICE_AXES & 1) != 0 ? SLICE_TAPS : 1); ++tx)
                sum += (w[0][tx] * w[1][ty] * w[2][tz]) * texture(s, vec3(pos[0][tx], pos[1][ty], pos[2][tz]));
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

#ifdef GRADIENT_OPACITY
// Gradient opacity (TransferFunction.gradient_opacity; gpu/gradient_opacity.py): the factor of the
// extinction at the stored gradient magnitude w = |grad t| * u_magnitude_scale (gradient.comp's;
// clamped to 1), tabled over w in GRADIENT_OPACITY entries.  The ray caster and classify.comp
// both apply it, so the illumination sees the matter the frame shows.
uniform sampler3D u_gradient_opacity;
uniform float u_magnitude_scale;
float gradient_factor(float w) {
    float x = table_coord(vec2(clamp(w, 0.0, 1.0)), vec2(float(GRADIENT_OPACITY))).x;
    return texture(u_gradient_opacity, vec3(x, 0.5, 0.5)).r;
}
#endif

vec3 world_to_tex(vec3 p_world) { return p_world / u_extent_mm + 0.5; }

bool inside_tex(vec3 p_tex) { return all(greaterThanEqual(p_tex, vec3(0.0))) && all(lessThanEqual(p_tex, vec3(1.0))); }
