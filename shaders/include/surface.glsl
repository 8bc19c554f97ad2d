// surface_point(): the point the light at p_tex is evaluated at.  The including file defines
// `float surface_sigma(vec3 p_tex)`, the extinction it reads: the passes the pre-classified one
// (illum_pass.glsl), the reference renders' exact shadows the post-classified one
// (illumination.glsl SHADOW_EXACT), so that both move the same points.
//
// Where p_tex lies in or beside a sharp surface, it is moved to u_surface_offset_mm outside
// that surface: to the point offset_mm out along the outward normal from where the extinction
// falls through half its largest value (IlluminationConfig surface_offset_voxels).  Every cell
// within reach of a surface, however deep, so stores the light of the same points, just
// outside it: smooth across the surface, where inside it fell from lit to dark within a cell.
// (Moved offset_mm from itself, a cell at depth d stored the light at offset_mm - d above the
// surface, and the light read at a surface depended on where the grid's cells fell against
// it: rings where a surface runs tangent to the grid planes, and a level of detail whose cells
// fall elsewhere lit differently, a seam.)  The normal and how much of a surface p_tex is in
// come from central differences over +-offset_mm; in soft, slowly varying tissue (no drop
// from most of the largest extinction to little within offset_mm each side of the crossing)
// p_tex moves offset_mm * |difference| / the largest extinction seen, which is small.
uniform float u_surface_offset_mm;  // 0: no offset

// Central differences of the extinction over +-d mm: (the differences, the largest value seen).
vec4 sigma_differences(vec3 p_tex, float d_mm) {
    vec3 h = vec3(d_mm) / u_extent_mm;
    float xp = surface_sigma(p_tex + vec3(h.x, 0.0, 0.0)), xm = surface_sigma(p_tex - vec3(h.x, 0.0, 0.0));
    float yp = surface_sigma(p_tex + vec3(0.0, h.y, 0.0)), ym = surface_sigma(p_tex - vec3(0.0, h.y, 0.0));
    float zp = surface_sigma(p_tex + vec3(0.0, 0.0, h.z)), zm = surface_sigma(p_tex - vec3(0.0, 0.0, h.z));
    return vec4(xp - xm, yp - ym, zp - zm, max(max(max(xp, xm), max(yp, ym)), max(zp, zm)));
}

// The point nearest p_tex within +-reach_mm along the unit mm direction n where the
// extinction falls through `level` (linearly between SURFACE_SEARCH_STEPS + 1 samples: a sixth
// of the offset apart at reach = 2 offsets; 12 left rings of 0.36 grey levels in lao on the
// sphere phantom where 24 leave 0.28), as a distance along n (positive: outwards); false if
// there is none.
const int SURFACE_SEARCH_STEPS = 24;
bool surface_crossing(vec3 p_tex, vec3 n, float level, float reach_mm, out float t) {
    float dt = 2.0 * reach_mm / float(SURFACE_SEARCH_STEPS);
    vec3 step_tex = n * dt / u_extent_mm;
    vec3 q = p_tex - n * reach_mm / u_extent_mm;
    float prev = surface_sigma(q);
    t = 2.0 * reach_mm;
    for (int k = 1; k <= SURFACE_SEARCH_STEPS; ++k) {
        q += step_tex;
        float s = surface_sigma(q);
        if (prev >= level && s < level) {  // the nearest: not a surface beyond a thin gap
            float tk = -reach_mm + dt * (float(k) - (level - s) / max(prev - s, 1e-9));
            if (abs(tk) < abs(t)) t = tk;
        }
        prev = s;
    }
    return t <= reach_mm;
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
    vec3 n = -g / len;  // outwards
    vec3 soft = p_tex + n * (min(len / top, 1.0) * offset_mm) / u_extent_mm;
    // The search reaches twice the offset, so that cells down to about the offset's depth plus
    // a partial-volume edge (those a coarse level's trilinear reconstruction at the surface
    // reads) find the surface too.
    float t;
    if (!surface_crossing(p_tex, n, 0.5 * top, 2.0 * offset_mm, t)) return soft;
    vec3 c = p_tex + n * t / u_extent_mm;
    vec3 out_tex = n * offset_mm / u_extent_mm;
    float drop = (surface_sigma(c - out_tex) - surface_sigma(c + out_tex)) / top;
    // ... and opaque: the optical depth of the offset's depth beneath it.  A ray sees into a
    // translucent layer (the skin under CT-Bone), where the deeper cells' own light is what it
    // shows; only below an opaque surface is every cell's light the one outside it.
    float tau = 0.0;
    for (int i = 0; i < 4; ++i) tau += surface_sigma(c - out_tex * ((float(i) + 0.5) / 4.0));
    tau *= offset_mm / 4.0;
    return mix(soft, c + out_tex, smoothstep(0.6, 0.9, drop) * smoothstep(1.0, 3.0, tau));
}
