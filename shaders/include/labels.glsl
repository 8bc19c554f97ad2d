// Segmentation labels, the ray caster's LABELS variant (gpu/labels.py says what each texture
// holds and why a segment's opacity is 1 - (1 - opacity)^|coverage change|).
#ifdef LABELS
uniform sampler3D u_label_field;    // R8, linear: the visible labels' smoothed mask; 0.5 is the surface
uniform usampler3D u_label_ids;     // R8UI, nearest: the label index a sample is coloured by
uniform sampler2D u_label_style;    // (256, 1): rgb and opacity per index (0: not drawn)
const float LABEL_LIGHT_OFFSET = 1.5;  // voxels outside a label surface its light is read at

// The labels' coverage at p_tex: 0 outside, 1 inside, the step sharpened about the 0.5 level.
float label_cover(vec3 p_tex) { return smoothstep(0.3, 0.7, texture(u_label_field, p_tex).r); }

// The label surface's normal at p_tex (world, unit): the field's gradient by central differences.
vec3 label_normal(vec3 p_tex) {
    vec3 d = 1.0 / vec3(textureSize(u_label_field, 0));
    vec3 g = vec3(texture(u_label_field, p_tex + vec3(d.x, 0.0, 0.0)).r - texture(u_label_field, p_tex - vec3(d.x, 0.0, 0.0)).r,
                  texture(u_label_field, p_tex + vec3(0.0, d.y, 0.0)).r - texture(u_label_field, p_tex - vec3(0.0, d.y, 0.0)).r,
                  texture(u_label_field, p_tex + vec3(0.0, 0.0, d.z)).r - texture(u_label_field, p_tex - vec3(0.0, 0.0, d.z)).r);
    return normalize(g / (d * u_extent_mm) + 1e-9);
}

// Premultiplied colour and opacity the labels add over a segment whose coverage runs from c0 to
// c1, coloured by the label at p_tex (its middle).
vec4 label_segment(float c0, float c1, vec3 p_tex) {
    float dc = abs(c1 - c0);
    if (dc <= 0.0) return vec4(0.0);
    ivec3 size = textureSize(u_label_ids, 0);
    uint id = texelFetch(u_label_ids, clamp(ivec3(p_tex * vec3(size)), ivec3(0), size - 1), 0).r;
    vec4 style = texelFetch(u_label_style, ivec2(int(id), 0), 0);
    float a = 1.0 - pow(1.0 - min(style.a, 0.999), dc);
    return vec4(style.rgb * a, a);
}
#endif
