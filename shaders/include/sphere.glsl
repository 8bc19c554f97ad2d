// Direction sets uploaded by gpu/illumination/sphere.py: xyz = unit vector in
// the mm (LPS) frame, w = weight (the scattering phase function value).
layout(std430, binding = 1) readonly buffer DirBuf { vec4 dirs[]; };

vec3 sphere_dir(int j) { return dirs[j].xyz; }
float sphere_weight(int j) { return dirs[j].w; }
