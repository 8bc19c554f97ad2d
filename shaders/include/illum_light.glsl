// The light a sample receives in the illuminated modes, from the cached terms
// and the frame's intensities.  Shared by raycast.comp (per sample) and
// illum_combine.comp (which bakes the part stored on the atlas grid once per
// refinement step), so both agree.  Needs SHADING_MODE and illumination.glsl.
uniform float u_ambient, u_light_intensity, u_scattering, u_lao_gain;

// The terms stored on the LAO/scattering atlas grid: LAO and in-scattering.
vec3 atlas_light(vec3 p_tex) {
#if SHADING_MODE == 2
    return vec3(u_light_intensity * u_lao_gain) * ambient_at(p_tex);
#elif SHADING_MODE == 4 || SHADING_MODE == 5
    vec3 light = vec3(u_ambient);
  #ifdef HAS_LAO
    light *= u_lao_gain * ambient_at(p_tex);
  #endif
  #if SHADING_MODE == 5
    light += vec3(u_scattering * scatter_at(p_tex));
  #endif
    return light;
#else
    return vec3(1.0);
#endif
}

// Direct light through the shadow volume (its own, coarser grid).
vec3 direct_light(vec3 p_tex) {
#if SHADING_MODE == 4 || SHADING_MODE == 5
    return vec3(u_light_intensity * shadow_at(p_tex));
#else
    return vec3(0.0);
#endif
}
