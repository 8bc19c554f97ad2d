// A block's per-axis voxel strides as the illumination index texture and the
// passes' target tables store them (gpu.blocks.stride_code): x | y << 4 | z << 8,
// each 1, 2, 4 or 8; 0 = an empty block.
vec3 lod_stride(uint code) { return vec3(uvec3(code, code >> 4u, code >> 8u) & 15u); }
