// Volume and transfer-function sampling shared by every pass.
// Naming: *_tex = normalised texture coordinates [0,1]^3 (voxel centres at
// (i+0.5)/n), *_world = millimetres in the LPS patient frame, volume centred.
uniform sampler3D u_volume;   // R16 normalised value t
uniform sampler2D u_tf;       // (N,1) rgb + extinction sigma [1/mm]
uniform vec3 u_extent_mm;     // physical size of the volume box

float sample_value(vec3 p_tex) { return texture(u_volume, p_tex).r; }

// Table entry i holds value t_i = i/(n-1) (voxlight.transfer.table_values);
// map t so that linear filtering interpolates between entries exactly.
vec2 table_coord(vec2 t, vec2 n) { return (t * (n - 1.0) + 0.5) / n; }

// rgb colour and extinction coefficient sigma (1/mm) at normalised value t.
vec4 tf_lookup(float t) {
    return texture(u_tf, vec2(table_coord(vec2(t), vec2(float(TF_TABLE_SIZE))).x, 0.5));
}

float sigma_at(vec3 p_tex) { return tf_lookup(sample_value(p_tex)).a; }

vec3 world_to_tex(vec3 p_world) { return p_world / u_extent_mm + 0.5; }

bool inside_tex(vec3 p_tex) { return all(greaterThanEqual(p_tex, vec3(0.0))) && all(lessThanEqual(p_tex, vec3(1.0))); }
