// Shared by the illumination passes (lao.comp, shadow_*.comp, scatter.comp):
// the work item -> (store cell, p_tex) mapping of gpu/illumination/layout.py
// and clipped optical-depth marching.  Distances are mm; sigma is the TF's
// extinction per mm, so results do not depend on step or voxel size.
#include "volume.glsl"

layout(local_size_x = 64) in;

struct Target { vec4 origin_stride; ivec4 offset; };
layout(std430, binding = 0) readonly buffer TargetBuf { Target targets[]; };

uniform ivec3 u_cells;   // cells per target this dispatch iterates (target_item), or the stored
                         // cube edge incl. the apron (apron_item)
uniform int u_cell0;     // target_item: first cell index iterated (1: an atlas block's interior, 0: all)
uniform vec3 u_grid;     // p_tex = (origin + l * stride) / u_grid
uniform uint u_first;    // first linear item of this dispatch
uniform uint u_end;      // one past the last item

bool target_item(out ivec3 store, out vec3 p_tex) {
    uint idx = u_first + gl_GlobalInvocationID.x;
    if (idx >= u_end) return false;
    uint cx = uint(u_cells.x), cy = uint(u_cells.y);
    uint per = cx * cy * uint(u_cells.z);
    uint b = idx / per;
    uint r = idx - b * per;
    ivec3 l = ivec3(int(r % cx), int((r / cx) % cy), int(r / (cx * cy))) + u_cell0;
    Target t = targets[b];
    // Positions outside the grid's voxel centres (atlas aprons at the volume's faces) are clamped
    // onto them, which is what clamp-to-edge filtering of a dense field would give there.
    vec3 pos = clamp(t.origin_stride.xyz + vec3(l) * t.origin_stride.w, vec3(0.5), u_grid - 0.5);
    p_tex = pos / u_grid;
    store = t.offset.xyz + l;
    return true;
}

// The apron pass (illum_apron.comp): item -> (target, cell l on the surface of the target's
// stored cube of edge e = u_cells.x, i.e. l in [0, e)^3 with some component 0 or e - 1).
// Items per target: e^3 - (e - 2)^3: the z = 0 and z = e - 1 faces, then a ring per layer.
bool apron_item(out Target t, out ivec3 l) {
    uint idx = u_first + gl_GlobalInvocationID.x;
    if (idx >= u_end) return false;
    int e = u_cells.x, m = e - 2;
    uint per = uint(e * e * e - m * m * m);
    uint b = idx / per;
    int r = int(idx - b * per);
    t = targets[b];
    int face = e * e;
    if (r < 2 * face) {
        l = ivec3(r % e, (r / e) % e, r < face ? 0 : e - 1);
    } else {
        r -= 2 * face;
        int ring = 4 * (e - 1);
        int z = r / ring;
        int q = r - z * ring;
        if (q < 2 * e) l = ivec3(q % e, q < e ? 0 : e - 1, z + 1);
        else { q -= 2 * e; l = ivec3((q & 1) * (e - 1), 1 + (q >> 1), z + 1); }
    }
    return true;
}

// The TF's extinction per voxel (gpu/illumination/passes.sigma_volume): the
// passes sample it pre-classified, one fetch a sample.
uniform sampler3D u_sigma;

// Extinction with the volume box as the medium: zero outside (no clamp-to-edge smear).
float sigma_clip(vec3 p_tex) { return inside_tex(p_tex) ? texture(u_sigma, p_tex).r : 0.0; }

// Optical depth of the segment p_tex + [0, length_mm] * dir_mm, midpoint rule with n equal steps.
float optical_depth(vec3 p_tex, vec3 dir_mm, float length_mm, int n) {
    float dt = length_mm / float(n);
    vec3 d = dir_mm * (dt / u_extent_mm);
    vec3 p = p_tex + 0.5 * d;
    float tau = 0.0;
    for (int k = 0; k < n; ++k) { tau += sigma_clip(p); p += d; }
    return tau * dt;
}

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
