// Shared by the illumination passes (lao.comp, shadow_*.comp, scatter.comp):
// the work item -> (store cell, p_tex) mapping of gpu/illumination/layout.py
// and clipped optical-depth marching.  Distances are mm; sigma is the TF's
// extinction per mm, so results do not depend on step or voxel size.
#include "volume.glsl"
#include "lod.glsl"

layout(local_size_x = 64) in;

// A group's targets (gpu/illumination/layout.py TargetGroup): one RGBA32UI texel each,
// TARGET_ROW a row.  (A texel fetch: llvmpipe loads a struct from a storage buffer
// several times slower.)
struct Target { vec3 origin; vec3 stride; uint stride_code; ivec3 offset; };
uniform usampler2D u_targets;
const uint TARGET_ROW = 1024u;

Target load_target(uint b) {
    uvec4 w = texelFetch(u_targets, ivec2(int(b % TARGET_ROW), int(b / TARGET_ROW)), 0);
    Target t;
    t.origin = (vec3(uvec3(w.x & 0xFFFFu, w.x >> 16, w.y & 0xFFFFu)) - 16.0) * 0.5;
    t.stride_code = w.y >> 16;
    t.stride = lod_stride(t.stride_code);
    t.offset = ivec3(uvec3(w.z & 0xFFFFu, w.z >> 16, w.w));
    return t;
}

uniform ivec3 u_cells;   // target_item: cells per target it iterates; apron_item: the stored box
uniform int u_cell0;     // target_item: first cell index iterated (1: an atlas block's interior, 0: all)
uniform ivec3 u_cell_shift; // target_item: log2 of the iterated box's edges if powers of two (atlas), else -1
uniform vec3 u_grid;     // p_tex = (origin + l * stride) / u_grid
uniform uint u_first;    // first linear item of this dispatch (apron_item: first target)
uniform uint u_end;      // one past the last item

bool target_item(out ivec3 store, out vec3 p_tex) {
    uint idx = u_first + gl_GlobalInvocationID.x;
    if (idx >= u_end) return false;
    uint b;
    ivec3 l;
    if (u_cell_shift.x >= 0) {  // shifts: llvmpipe has no vector integer division
        uvec3 m = uvec3(u_cell_shift), mask = (uvec3(1u) << m) - 1u;
        b = idx >> (m.x + m.y + m.z);
        l = ivec3(uvec3(idx, idx >> m.x, idx >> (m.x + m.y)) & mask);
    } else {
        uint cx = uint(u_cells.x), cy = uint(u_cells.y);
        uint per = cx * cy * uint(u_cells.z);
        b = idx / per;
        uint r = idx - b * per;
        l = ivec3(int(r % cx), int((r / cx) % cy), int(r / (cx * cy)));
    }
    l += u_cell0;
    Target t = load_target(b);
    // Positions outside the grid's voxel centres (atlas aprons at the volume's faces) are clamped
    // onto them, which is what clamp-to-edge filtering of a dense field would give there.
    vec3 pos = clamp(t.origin + vec3(l) * t.stride, vec3(0.5), u_grid - 0.5);
    p_tex = pos / u_grid;
    store = t.offset + l;
    return true;
}

// floor(r / d) for 0 <= r < 2^12, 2 <= d < 2^7, without integer division: (r + 1/2) / d is at
// least 1/(2d) away from an integer, far more than the float rounding.
int small_div(int r, int d) { return int((float(r) + 0.5) / float(d)); }

// The apron pass (illum_apron.comp): work group row y = target u_first + y, x = cell of the
// surface of the target's stored box of edges e = u_cells (l in [0, e) with some component
// 0 or e - 1): e.x e.y e.z - (e.x - 2)(e.y - 2)(e.z - 2) cells, the z = 0 and z = e.z - 1
// faces, then a ring per layer.
bool apron_item(out Target t, out ivec3 l) {
    ivec3 e = u_cells, m = e - 2;
    int r = int(gl_GlobalInvocationID.x);
    if (r >= e.x * e.y * e.z - m.x * m.y * m.z) return false;
    t = load_target(u_first + gl_WorkGroupID.y);
    int face = e.x * e.y;
    if (r < 2 * face) {
        int z = r < face ? 0 : 1;
        r -= z * face;
        int y = small_div(r, e.x);
        l = ivec3(r - y * e.x, y, z * (e.z - 1));
    } else {
        r -= 2 * face;
        int ring = 2 * e.x + 2 * (e.y - 2);
        int z = small_div(r, ring);
        int q = r - z * ring;
        if (q < 2 * e.x) {
            int side = q < e.x ? 0 : 1;
            l = ivec3(q - side * e.x, side * (e.y - 1), z + 1);
        } else {
            q -= 2 * e.x;
            l = ivec3((q & 1) * (e.x - 1), 1 + (q >> 1), z + 1);
        }
    }
    return true;
}

// The TF's extinction per voxel (gpu/illumination/passes.sigma_volume): the
// passes sample it pre-classified, one fetch a sample.
uniform sampler3D u_sigma;

// Distance in mm from p_tex along the unit mm direction to the volume box's boundary.
float exit_distance(vec3 p_tex, vec3 dir_mm) {
    vec3 d = dir_mm / u_extent_mm;
    float s = 1e30;
    for (int i = 0; i < 3; ++i) {
        if (d[i] > 1e-12) s = min(s, (1.0 - p_tex[i]) / d[i]);
        else if (d[i] < -1e-12) s = min(s, -p_tex[i] / d[i]);
    }
    return max(s, 0.0);
}

// The volume box is the medium: sigma = 0 outside it.  Rays start inside the box (at a cell of
// the grid) and the box is convex, so the samples inside are a prefix of the ray's: the samples
// at distances t0 + (k + 1/2) dt, k < n, that are <= the exit distance.  Marching only those
// replaces a per-sample inside test (and skips the samples outside): lao.comp.
int samples_inside(vec3 p_tex, vec3 dir_mm, float t0, float dt, int n) {
    return clamp(int(floor((exit_distance(p_tex, dir_mm) - t0) / dt - 0.5)) + 1, 0, n);
}

// MEDIUM_BOX: the medium is the crop box [u_medium_min, u_medium_max] (tex coordinates;
// IlluminationParams.crop_illumination), so the cut-away matter neither occludes nor scatters
// and cut faces are lit.  The volume box still bounds the marching (exit_distance): the crop box
// lies within it.
#ifdef MEDIUM_BOX
uniform vec3 u_medium_min;
uniform vec3 u_medium_max;
bool inside_medium(vec3 p_tex) {
    return all(greaterThanEqual(p_tex, u_medium_min)) && all(lessThanEqual(p_tex, u_medium_max));
}
#else
bool inside_medium(vec3 p_tex) { return inside_tex(p_tex); }
#endif

// Extinction with the volume box (or the crop box) as the medium: zero outside (no clamp-to-edge smear).
float sigma_clip(vec3 p_tex) { return inside_medium(p_tex) ? texture(u_sigma, p_tex).r : 0.0; }

// Optical depth of the segment p_tex + [0, length_mm] * dir_mm, midpoint rule with n equal steps.
// (A per-sample inside test: marching samples_inside() instead measured no faster here.)
float optical_depth(vec3 p_tex, vec3 dir_mm, float length_mm, int n) {
    float dt = length_mm / float(n);
    vec3 d = dir_mm * (dt / u_extent_mm);
    vec3 p = p_tex + 0.5 * d;
    float tau = 0.0;
    for (int k = 0; k < n; ++k) { tau += sigma_clip(p); p += d; }
    return tau * dt;
}

// The light is evaluated at surface_point(p) (include/surface.glsl), from the pre-classified extinction.
float surface_sigma(vec3 p_tex) { return sigma_clip(p_tex); }
#include "surface.glsl"

// A target cell's surface point from its stored move (SURFACE_SHIFT: the LAO and scattering
// passes, surface_shift.comp), else the cell itself.
#ifdef SURFACE_SHIFT
uniform sampler3D u_surface_shift;
vec3 shifted(ivec3 store, vec3 p_tex) { return p_tex + texelFetch(u_surface_shift, store, 0).xyz; }
#else
vec3 shifted(ivec3 store, vec3 p_tex) { return p_tex; }
#endif
