// Precomputed gradient texture: central differences in millimetres of the
// normalised value, encoded as xyz = unit normal * 0.5 + 0.5 (pointing from
// dense to less dense, i.e. -grad) and w = |grad| * u_magnitude_scale.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
uniform sampler3D u_volume;
uniform ivec3 u_volume_size;
uniform vec3 u_spacing_mm;
uniform float u_magnitude_scale;
layout(rgba8, binding = 0) writeonly uniform image3D u_gradient;

float v(ivec3 p) { return texelFetch(u_volume, clamp(p, ivec3(0), u_volume_size - 1), 0).r; }

void main() {
    ivec3 p = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(p, u_volume_size))) return;
    vec3 g = vec3(v(p + ivec3(1, 0, 0)) - v(p - ivec3(1, 0, 0)),
                  v(p + ivec3(0, 1, 0)) - v(p - ivec3(0, 1, 0)),
                  v(p + ivec3(0, 0, 1)) - v(p - ivec3(0, 0, 1))) / (2.0 * u_spacing_mm);
    float m = length(g);
    vec3 n = m > 1e-9 ? -g / m : vec3(0.0);
    imageStore(u_gradient, p, vec4(n * 0.5 + 0.5, clamp(m * u_magnitude_scale, 0.0, 1.0)));
}
