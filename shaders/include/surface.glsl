// surface_point(): the point the light at p_tex is evaluated at.  The including file defines
// `float surface_sigma(vec3 p_tex)`, the extinction it reads: the passes the pre-classified one
// (illum_pass.glsl), the reference renders' exact shadows the post-classified one
// (illumination.glsl SHADOW_EXACT), so that both move the same points.
//
// p_tex is moved u_surface_offset_mm along the outward
// normal of the extinction where p_tex lies in a surface (IlluminationConfig
// surface_offset_voxels).  The normal and how much of a surface p_tex is in come from central
// differences over +-u_surface_offset_mm (so they reach down to the offset's depth); the weight is
// |difference| / the largest extinction seen (1 at a sharp surface with empty space on one
// side, 0 in homogeneous material, small in soft, slowly varying tissue).  So inside an opaque
// layer, down to about the offset's depth, the light is the one just outside it: smooth across
// the surface, where inside it fell from lit to dark within a cell.
uniform float u_surface_offset_mm;  // 0: no offset

// Central differences of the extinction over +-d mm: (the differences, the largest value seen).
vec4 sigma_differences(vec3 p_tex, float d_mm) {
    vec3 h = vec3(d_mm) / u_extent_mm;
    float xp = surface_sigma(p_tex + vec3(h.x, 0.0, 0.0)), xm = surface_sigma(p_tex - vec3(h.x, 0.0, 0.0));
    float yp = surface_sigma(p_tex + vec3(0.0, h.y, 0.0)), ym = surface_sigma(p_tex - vec3(0.0, h.y, 0.0));
    float zp = surface_sigma(p_tex + vec3(0.0, 0.0, h.z)), zm = surface_sigma(p_tex - vec3(0.0, 0.0, h.z));
    return vec4(xp - xm, yp - ym, zp - zm, max(max(max(xp, xm), max(yp, ym)), max(zp, zm)));
}

vec3 surface_point(vec3 p_tex) {
    if (u_surface_offset_mm <= 0.0) return p_tex;
    // The same distance at every level of detail: scaled with a block's stride, the coarse
    // blocks' light (seen from further out) made a seam against the finer ones.
    float offset_mm = u_surface_offset_mm;
    // (Differences at a third of the offset added to these, for layers thinner than it, made
    // the 2 mm shell phantom's rings worse: global 7.6 -> 10.7 grey levels at 256^2.)
    vec4 wide = sigma_differences(p_tex, offset_mm);
    vec3 g = wide.xyz;
    float top = max(wide.w, surface_sigma(p_tex));
    float len = length(g);
    if (len <= 1e-6 * top || top <= 0.0) return p_tex;
    float weight = min(len / top, 1.0);
    return p_tex - (g / len) * (weight * offset_mm) / u_extent_mm;
}
