// Variants: LAO_FORMAT (r16f grey | rgba16f with emission), LAO_EMISSION,
// LAO_UNIFORM (light contribution distributed evenly along the ray instead of
// only at the sphere boundary).
// Local ambient occlusion, one batch of directions [u_dir_first, +u_dir_count)
// folded into the running average in u_out.  Integral: see
// gpu/illumination/passes.py (LAO) and tests/illum_reference.py (lao).
#include "illum_pass.glsl"
#include "sphere.glsl"

#ifndef LAO_FORMAT
#define LAO_FORMAT r16f
#endif
layout(LAO_FORMAT, binding = 0) uniform image3D u_out;

uniform float u_radius_mm;
uniform float u_offset_mm;     // rays start this far out (no self-occlusion by the voxel itself)
uniform int u_nsamples;        // samples per ray (equal steps of (radius - offset) / n)
uniform int u_dir_first;
uniform int u_dir_count;
uniform float u_emit_strength;
uniform float u_emit_threshold; // normalised value where emission starts (ramp width 0.05)

const float TAU_MAX = 16.0;    // exp(-16) ~ 1e-7: nothing further matters

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    float dt = (u_radius_mm - u_offset_mm) / float(u_nsamples);
    vec3 sum = vec3(0.0);
    for (int j = u_dir_first; j < u_dir_first + u_dir_count; ++j) {
        vec3 d = sphere_dir(j) * (dt / u_extent_mm);
        vec3 q = p + sphere_dir(j) * (u_offset_mm / u_extent_mm) + 0.5 * d;
        float tau = 0.0, light = 0.0;
        vec3 emit = vec3(0.0);
        for (int k = 0; k < u_nsamples; ++k) {
#ifdef LAO_EMISSION
            // Emission needs the colour and the value: post-classified here.
            float t = sample_value(q);
            vec4 c = tf_lookup(t);
            float s = inside_tex(q) ? c.a : 0.0;
#else
            float s = sigma_clip(q);
#endif
#ifdef LAO_EMISSION
            float w = clamp((t - u_emit_threshold) * 20.0, 0.0, 1.0);
            emit += exp(-tau) * (1.0 - exp(-s * dt)) * w * c.rgb;
#endif
            tau += s * dt;
#ifdef LAO_UNIFORM
            light += exp(-tau);
#endif
            q += d;
            if (tau > TAU_MAX) break;
        }
#ifdef LAO_UNIFORM
        float a = light / float(u_nsamples);
#else
        float a = exp(-tau);
#endif
        sum += vec3(a) + u_emit_strength * emit;
    }
    vec3 prev = (u_dir_first > 0) ? imageLoad(u_out, store).rgb : vec3(0.0);
    vec3 avg = (prev * float(u_dir_first) + sum) / float(u_dir_first + u_dir_count);
    imageStore(u_out, store, vec4(avg, 1.0));
}
