// Volume and transfer-function sampling shared by every pass.
// Naming: *_tex = normalised texture coordinates [0,1]^3 (voxel centres at
// (i+0.5)/n), *_world = millimetres in the LPS patient frame, volume centred.
uniform sampler3D u_volume;   // R16 normalised value t
uniform sampler2D u_tf;       // (N,1) rgb + extinction sigma [1/mm]
uniform vec3 u_extent_mm;     // physical size of the volume box

#ifndef SMOOTH_AXES
#define SMOOTH_AXES 0
#endif

// Thick slices (RenderRequest.smooth_slices; gpu/raycast.py smooth_axes sets SMOOTH_AXES, bit 0 x,
// 1 y, 2 z): along those axes a texture is read as a cubic B-spline, C2, where the linear filter is
// only C0 across each slice and draws terraces on a surface that crosses coarse slices at a slant.
// Along each such axis the B-spline's four taps come from two linear fetches, each placed between
// two voxels where the linear filter gives the ratio of their weights (Sigg and Hadwiger, "Fast
// third-order texture filtering", GPU Gems 2, ch. 20): 2 fetches for one axis, 8 for all three.
// The B-spline approximates: at a voxel centre it reads (v[i-1] + 4 v[i] + v[i+1]) / 6.
vec4 texture_filtered(sampler3D s, vec3 p_tex) {
#if SMOOTH_AXES == 0
    return texture(s, p_tex);
#else
    const bvec3 smoothed = bvec3((SMOOTH_AXES & 1) != 0, (SMOOTH_AXES & 2) != 0, (SMOOTH_AXES & 4) != 0);
    vec3 n = vec3(textureSize(s, 0));
    vec3 x = p_tex * n - 0.5;  // voxel coordinates: voxel i's centre at i
    vec3 i = floor(x), f = x - i, g = 1.0 - f;
    vec3 w0 = g * g * g / 6.0, w3 = f * f * f / 6.0;  // the taps at voxels i-1 and i+2
    vec3 w1 = 2.0 / 3.0 - 0.5 * f * f * (2.0 - f);    // and at i (w2 = 1 - w0 - w1 - w3)
    vec3 w_lo = w0 + w1;                                 // the fetch between voxels i-1 and i
    vec3 lo = mix(p_tex, (i - 0.5 + w1 / w_lo) / n, smoothed);
    vec3 hi = mix(p_tex, (i + 1.5 + w3 / (1.0 - w_lo)) / n, smoothed);  // between i+1 and i+2
    w_lo = mix(vec3(1.0), w_lo, smoothed);
    vec4 sum = vec4(0.0);
    for (int c = 0; c < 8; ++c) {  // the corners along the smoothed axes (unrolled: constants)
        if ((c & ~SMOOTH_AXES) != 0) continue;
        bvec3 upper = bvec3((c & 1) != 0, (c & 2) != 0, (c & 4) != 0);
        vec3 w = mix(w_lo, 1.0 - w_lo, upper);
        sum += (w.x * w.y * w.z) * texture(s, mix(lo, hi, upper));
    }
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
