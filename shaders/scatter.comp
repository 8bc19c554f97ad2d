// First-order scattering, one batch of in-scattering directions folded into
// the phase-weighted running average in u_out:
//   S(x) = sum_j w_j T_loc(x, x + R w_j) T_shadow(x + R w_j) / sum_j w_j,
//   w_j = p_HG(dot(l, w_j); g)   (l: unit vector towards the light).
// See gpu/illumination/passes.py for the derivation.
#include "illum_pass.glsl"
#include "sphere.glsl"

layout(r16f, binding = 0) uniform image3D u_out;
uniform sampler3D u_shadow;
uniform float u_radius_mm;
uniform int u_nsamples;
uniform float u_wprev;   // sum of the weights already in u_out
uniform float u_wtotal;  // u_wprev + the weights of this batch

void main() {
    ivec3 store; vec3 p;
    if (!target_item(store, p)) return;
    p = shifted(store, p);
    float sum = 0.0;
    for (int j = u_dir_first; j < u_dir_first + u_dir_count; ++j) {
        vec3 w = sphere_dir(j);
        float t_loc = exp(-optical_depth(p, w, u_radius_mm, u_nsamples));
        float t_sh = textureLod(u_shadow, p + w * (u_radius_mm / u_extent_mm), 0.0).r;
        sum += sphere_weight(j) * t_loc * t_sh;
    }
    float prev = (u_wprev > 0.0) ? imageLoad(u_out, store).r : 0.0;
    imageStore(u_out, store, vec4((prev * u_wprev + sum) / u_wtotal));
}
