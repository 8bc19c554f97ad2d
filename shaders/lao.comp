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
uniform float u_emit_strength;
uniform float u_emit_threshold; // normalised value where emission starts (ramp width 0.05)

// No early ray termination (tau > 16): on llvmpipe a SIMD loop ends only when all its lanes
// are done, and the per-sample test cost more than it saved (CT head, 4 directions a
// dispatch: ~4 % slower with it at a radius of 8 voxels, ~6 % at 24).

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    p = shifted(store, p);
    float dt = (u_radius_mm - u_offset_mm) / float(u_nsamples);
    vec3 sum = vec3(0.0);
    for (int j = u_dir_first; j < u_dir_first + u_dir_count; ++j) {
        vec3 d = sphere_dir(j) * (dt / u_extent_mm);
        vec3 q = p + sphere_dir(j) * (u_offset_mm / u_extent_mm) + 0.5 * d;
        float tau = 0.0, light = 0.0;
        vec3 emit = vec3(0.0);
        // sigma = 0 beyond the box exit: march the samples inside only (illum_pass.glsl)
        int kin = samples_inside(p, sphere_dir(j), u_offset_mm, dt, u_nsamples);
        for (int k = 0; k < kin; ++k) {
#ifdef LAO_EMISSION
            // Emission needs the colour and the value: post-classified here.
            float t = sample_value(q);
            vec4 c = tf_lookup(t);
            float s = c.a;
#ifdef MEDIUM_BOX
            if (!inside_medium(q)) { s = 0.0; t = 0.0; }  // cut away: neither occludes nor glows
#endif
#elif defined(MEDIUM_BOX)
            float s = sigma_clip(q);  // the samples inside the volume box: some may be cut away
#else
            float s = texture(u_sigma, q).r;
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
        }
#ifdef LAO_UNIFORM
        light += float(u_nsamples - kin) * exp(-tau);  // the samples outside: tau stays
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
