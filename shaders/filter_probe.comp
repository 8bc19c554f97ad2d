// Test probe: volume.glsl's sample_value() (texture_filtered() with SLICE_FILTER, SLICE_AXES) at given points
// (tests/test_thick_slices.py compares it with numpy's cubic filters).
#include "volume.glsl"
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer Points { vec4 points[]; };  // xyz: p_tex
layout(std430, binding = 1) writeonly buffer Values { float values[]; };

void main() {
    uint i = gl_GlobalInvocationID.x;
    values[i] = sample_value(points[i].xyz);
}
