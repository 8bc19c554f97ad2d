// Shadow volume by a slice sweep towards the light: one dispatch per grid slice
// perpendicular to the sweep axis, starting at the slice nearest the light.  A grid
// point x takes the transmittance of the point p = x + u_step_mm * l one slice nearer
// the light (a bilinear fetch in the slice swept just before, kept in a small 2-D
// texture: ping-pong, u_prev -> u_next) times the transmittance of the segment [x, p],
// marched at the volume's resolution:
//   T(x) = T(p) exp(-integral_x^p sigma).
// One fetch of the previous slice and u_nsub of the extinction per point, whatever the
// path length: so the grid can have the volume's own resolution (gpu/illumination/passes.py).
#include "illum_pass.glsl"

layout(r16f, binding = 0) writeonly uniform image3D u_out;
layout(r32f, binding = 1) writeonly uniform image2D u_next;
uniform sampler2D u_prev;      // the previous slice (its axes a, b as below), border 1
uniform ivec3 u_dims;          // grid size
uniform int u_axis;            // sweep axis (0, 1, 2)
uniform int u_slice;           // the slice of this dispatch
uniform bool u_first_slice;         // the slice nearest the light (no grid slice before it)
uniform vec3 u_light;          // unit vector towards the light (mm frame)
uniform float u_step_mm;       // path length from a slice to the next one towards the light
uniform int u_nsub;            // extinction samples on that path

void main() {
    int a = u_axis == 0 ? 1 : 0, b = u_axis == 2 ? 1 : 2;  // the faster memory axis varies fastest
    int n_a = u_dims[a];
    int idx = int(gl_GlobalInvocationID.x);
    if (idx >= n_a * u_dims[b]) return;
    ivec3 cell;
    cell[u_axis] = u_slice;
    cell[a] = idx % n_a;
    cell[b] = idx / n_a;
    vec3 x = (vec3(cell) + 0.5) / vec3(u_dims);
    vec3 p = x + u_light * (u_step_mm / u_extent_mm);
    // Beyond the box the light is unobstructed: the slice textures' border is 1, and between a
    // side face and the first cell centres (half a cell) the coordinate is stretched so that the
    // face itself reads 1 (clamping to the edge cells would carry their longer paths along
    // the face; a plain border would read (1 + edge) / 2 at the face).
    vec2 n_ab = vec2(u_dims[a], u_dims[b]);
    vec2 c = vec2(p[a], p[b]) * n_ab;
    c = mix(c, 2.0 * c - 0.5, lessThan(c, vec2(0.5)));
    c = mix(c, 2.0 * c - n_ab + 0.5, greaterThan(c, n_ab - 0.5));
    float t_prev = u_first_slice ? 1.0 : textureLod(u_prev, c / n_ab, 0.0).r;
    float t = t_prev * exp(-optical_depth(x, u_light, u_step_mm, u_nsub));
    imageStore(u_out, cell, vec4(t));
    imageStore(u_next, ivec2(cell[a], cell[b]), vec4(t));
}
