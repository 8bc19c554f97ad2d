// Pre-classification for the illumination passes: the TF's extinction sigma
// (1/mm) at every voxel, stored R16F (gpu/illumination/passes.sigma_volume).
//
// Anti-aliased: the mean of sigma over the values a box of u_filter_mm across the local
// gradient covers, [t - d, t + d] with d = |grad t| u_filter_mm / 2, from the TF's exact
// cumulative extinction (TransferFunction.cumulative_extinction_table).  A point
// classification of an opaque TF is a binary field at the voxels (CT-AAA's ramp spans 22 HU,
// a hundredth of a millimetre of a bone edge): the passes then saw a sphere as a stack of
// voxel terraces, and their light had rings wherever the surface ran tangent to a grid plane.
//
// Only the skip blocks whose values can classify to some extinction are computed (the rest of
// the texture is 0, as the TF gives there: gpu/illumination/passes.sigma_volume), listed like
// gradient.comp's: BLOCK/LX x BLOCK/LY x (n * BLOCK/LZ) work groups for n blocks whose voxel
// origins are in `Blocks`, u_first_block onwards (a whole-volume pass took 5.8 s of a large
// volume's first frame, issue 20).
layout(local_size_x = LX, local_size_y = LY, local_size_z = LZ) in;
#include "volume.glsl"
layout(r16f, binding = 0) writeonly uniform image3D u_out;
uniform sampler2D u_cumulative;   // (CUMULATIVE_SIZE, 1) R32F: C(t), the integral of sigma dt
uniform ivec3 u_size;
uniform vec3 u_spacing_mm;
uniform float u_filter_mm;        // 0: point classification
uniform int u_first_block;
layout(std430, binding = 0) readonly buffer Blocks { ivec4 block_origin[]; };

const int GZ = BLOCK / LZ;  // work groups along z per block

float cumulative(float t) {
    return texture(u_cumulative, vec2(table_coord(vec2(clamp(t, 0.0, 1.0)), vec2(float(CUMULATIVE_SIZE))).x, 0.5)).r;
}

void main() {
    ivec3 group = ivec3(gl_WorkGroupID);
    ivec3 p = block_origin[u_first_block + group.z / GZ].xyz
              + ivec3(LX, LY, LZ) * ivec3(group.x, group.y, group.z % GZ) + ivec3(gl_LocalInvocationID);
    if (any(greaterThanEqual(p, u_size))) return;
    float t = texelFetch(u_volume, p, 0).r;
    vec3 g = voxel_gradient(p, u_size, u_spacing_mm);
    float d = 0.5 * length(g) * u_filter_mm;
    float lo = clamp(t - d, 0.0, 1.0), hi = clamp(t + d, 0.0, 1.0);
    // Below a 16th of a table entry the difference quotient loses precision: the point value.
    float sigma = hi - lo > 1.0 / (16.0 * float(CUMULATIVE_SIZE)) ? (cumulative(hi) - cumulative(lo)) / (hi - lo)
                                                                   : tf_lookup(t).a;
#ifdef GRADIENT_OPACITY
    sigma *= gradient_factor(length(g) * u_magnitude_scale);  // as the ray caster scales it
#endif
    imageStore(u_out, p, vec4(max(sigma, 0.0)));
}
