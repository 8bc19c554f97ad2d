// Test probe: shading.glsl's mode_light() for SHADING_MODE at given term values
// (tests/test_modes.py checks voxlight/modes.py's unoccluded_light against it).
#include "illumination.glsl"
#include "shading.glsl"
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer Terms { vec4 terms[]; };  // lao, shadow, scatter
layout(std430, binding = 1) writeonly buffer Light { vec4 light[]; };

void main() {
    uint i = gl_GlobalInvocationID.x;
    vec4 t = terms[i];
    light[i] = vec4(mode_light(vec3(t.x), t.y, t.z), 0.0);
}
