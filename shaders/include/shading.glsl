// What each shading mode does with its terms: the one shader file a new mode
// touches (with its row in voxlight/modes.py, whose MODE_* constants
// gpu/shaderlib.py writes into every program's header; SHADING_MODE is one
// of them).  Shared by raycast.comp and the bakes (illum_combine.comp,
// illum_prelit.comp), so they agree.  Needs illumination.glsl.
//
// mode_light(): the view-independent light of the cached terms with the
// frame's intensities.  The bakes store it; the ray caster computes it per
// sample when nothing is baked.  With every term 1 it is the mode's
// unoccluded_light in voxlight/modes.py.
// shade(): a sample's shaded colour from that light.

// The intensities mode_light() reads: a baked texture is keyed by them
// (gpu/illumination/terms.py BAKED_INTENSITIES: the light's and each term's).
uniform float u_ambient, u_light_intensity, u_scattering, u_lao_gain;
// The per-frame rest.
uniform float u_diffuse, u_specular, u_shininess, u_emission;
uniform vec3 u_light_world;          // unit vector towards the light
uniform sampler3D u_gradient;        // xyz = -grad (RGBA16F), w = |grad| (scaled; gradient.comp)

vec3 mode_light(vec3 lao, float shadow, float scatter) {
#if SHADING_MODE == MODE_LAO
    return vec3(u_light_intensity * u_lao_gain) * lao;
#elif SHADING_MODE == MODE_LAO_DIFFUSE  // shade() applies the gain
    return lao;
#elif SHADING_MODE == MODE_GLOBAL
    return vec3(u_ambient) + vec3(u_light_intensity * shadow);
#elif SHADING_MODE == MODE_SCATTERING
    // Scaled by (ambient + light) / (ambient + light + scattering): unoccluded, a surface gets
    // global's light, and `scattering` sets the share of in-scattered light, not the exposure.
    // (Unscaled, a lit opaque surface got about twice diffuse's light and turned white, once it
    // no longer shadowed itself; voxlight/modes.py's unoccluded_light is the same sum.)
    vec3 light = vec3(u_ambient);
    light *= u_lao_gain * lao;
    light += vec3(u_scattering * scatter);
    light += vec3(u_light_intensity * shadow);
    return light * ((u_ambient + u_light_intensity) / max(u_ambient + u_light_intensity + u_scattering, 1e-6));
#else
    return vec3(1.0);
#endif
}

// mode_light() of the terms stored at p_tex.
vec3 mode_light_at(vec3 p_tex) {
#ifdef HAS_LAO
    vec3 lao = ambient_at(p_tex);
#else
    vec3 lao = vec3(1.0);
#endif
#ifdef HAS_SHADOW
    float shadow = shadow_at(p_tex);
#else
    float shadow = 1.0;
#endif
#ifdef HAS_SCATTER
    float scatter = scatter_at(p_tex);
#else
    float scatter = 1.0;
#endif
    return mode_light(lao, shadow, scatter);
}

// A crop plane the ray entered through, set by the ray caster per shaded sample: xyz its normal
// (world, towards the viewer), w how far it replaces the gradient's normal (1 over the first two
// voxels behind the cut, where an opaque cut face takes its colour, fading to 0 at four).  A cut is a surface whatever the matter's own gradient there: inside bone that
// is the noise of the data, and the cut face was salt and pepper.  0: no cut (every other shader).
vec4 cut_face = vec4(0.0);
#ifdef LABELS
// A label's surface normal (world), set by the ray caster while it shades a label's segment (w 1:
// it replaces the gradient's; raycast.comp shade_label).  0: a sample of the volume.
vec4 label_surface = vec4(0.0);
#endif

// Blinn-Phong from the gradient (the modes with the gradient term).
struct Surface { float lit; float weight; float spec; };
Surface surface_at(vec3 p_tex, vec3 half_dir) {
    // Read with the value's filter (thick slices, volume.glsl): gradient.comp's central differences
    // are at each voxel centre the derivative of the Catmull-Rom and of the B-spline curve along
    // the thick axis, so between the centres the normal follows the surface as filtered.
    vec4 g = texture_filtered(u_gradient, p_tex);
    vec3 n = normalize(g.xyz + 1e-9);
    Surface s;
    s.weight = smoothstep(0.0, 0.15, g.w);  // no shading in homogeneous tissue
#ifdef LABELS
    if (label_surface.w > 0.0) {
        n = label_surface.xyz;
        s.weight = 1.0;
    }
#endif
    if (cut_face.w > 0.0) {
        n = normalize(mix(dot(n, cut_face.xyz) < 0.0 ? -n : n, cut_face.xyz, cut_face.w));
        s.weight = max(s.weight, cut_face.w);
    }
    float ndl = abs(dot(n, u_light_world));
    s.spec = u_specular * pow(abs(dot(n, half_dir)), u_shininess);
    s.lit = mix(u_ambient + u_diffuse, u_ambient + u_diffuse * ndl * u_light_intensity, s.weight);
    return s;
}

// Shaded, premultiplied colour of a segment from its premultiplied colour
// rgb = colour * alpha, its opacity alpha and mode_light() at the sample (the
// light is linear in the colour, so no division by alpha is needed).
vec3 shade(vec3 rgb, float alpha, vec3 p_tex, vec3 half_dir, vec3 light) {
#if SHADING_MODE == MODE_EMISSION
    return rgb * (1.0 + u_emission);
#elif SHADING_MODE == MODE_DIFFUSE
    Surface s = surface_at(p_tex, half_dir);
    return rgb * s.lit + alpha * s.weight * s.spec * u_light_intensity + rgb * u_emission;
#elif SHADING_MODE == MODE_LAO_DIFFUSE
    Surface s = surface_at(p_tex, half_dir);
    return u_lao_gain * light * (rgb * s.lit + alpha * s.weight * s.spec) + rgb * u_emission;
#else  // lao, global, scattering: colour times the light of the cached terms
    return rgb * (light + u_emission);
#endif
}

// The projection modes (Mode.composite: mip, minip, average): the colour of the value a ray
// projects (its maximum, minimum or mean) from `samples` samples.  Shown through the TF: its
// colour with its opacity relative to the TF's largest (u_tf_alpha_max), premultiplied, so the
// opacity ramp of a MIP preset (CT-MIP, MR-MIP) is the grey ramp of its window and window/level
// moves it; a ray that met no sample shows the background.  Other modes cast with a projection
// (gpu/raycast.py composite=) show the normalised value itself (the tests' oracles).
uniform float u_tf_alpha_max;
vec4 projected(float value, int samples) {
#if SHADING_MODE == MODE_MIP || SHADING_MODE == MODE_MINIP || SHADING_MODE == MODE_AVERAGE
    if (samples == 0) return vec4(0.0);
    vec4 s = tf_lookup(value);
    float a = clamp((1.0 - exp(-s.a)) / u_tf_alpha_max, 0.0, 1.0);
    return vec4(s.rgb * a, a);
#else
    return vec4(vec3(value), 1.0);
#endif
}
