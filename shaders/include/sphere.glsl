// The directions of one dispatch, [u_dir_first, u_dir_first + u_dir_count)
// with u_dir_count <= DIR_BATCH (gpu/illumination/passes.py sets them from the
// sets of gpu/illumination/sphere.py): xyz = unit vector in the mm (LPS)
// frame, w = weight (the scattering phase function value).  A uniform array,
// not a storage buffer: llvmpipe loads from a storage buffer several times
// slower, and LAO's rays are short (CT head: 35 -> 26 ms a direction).
#define DIR_BATCH 64
uniform int u_dir_first;
uniform int u_dir_count;
uniform vec4 u_dirs[DIR_BATCH];

vec3 sphere_dir(int j) { return u_dirs[j - u_dir_first].xyz; }
float sphere_weight(int j) { return u_dirs[j - u_dir_first].w; }
