// Ray caster: one invocation per pixel, front-to-back compositing in world
// space (mm, LPS, volume centred), block-level empty-space skipping,
// pre-integrated classification, early ray termination.
//
// Variant defines (compile time, few): SHADING_MODE (one of the MODE_*
// constants of voxlight/modes.py; what each does is include/shading.glsl),
// COMPOSITE (0 dvr, 1 mip, 2 average, 3 minip: Mode.composite), HAS_LAO / HAS_SHADOW / HAS_SCATTER
// (from the illumination state), HAS_COMBINED (the mode's light baked on the atlas),
// PRELIT (value and baked light from one RG16 texture, gpu/illumination/combine.py),
// SKIP_EMPTY, PREINTEGRATE, JITTER (0/1; constants, not uniforms: llvmpipe
// does not hoist uniform branches out of the sample loop, 10 % of a frame).
// GRADIENT_OPACITY (the factor table's size; TransferFunction.gradient_opacity, gpu/gradient_opacity.py).
// SLICE_FILTER, SLICE_AXES (include/volume.glsl: the cubic filter the value and the gradient are
// read with along thick slices, and the axes; none by default).
// LABELS (a segmentation's surfaces, include/labels.glsl and gpu/labels.py).
// COUNT_SAMPLES (debug, never set in production): per-pixel work counters for
// bench/frame_cost.py.  OPAQUE_ALPHA (bench/raycast_variants.py): the early termination's opacity
// (0.995).  PIXEL_LIST: cast only the pixels of a list, one a lane
// (image-space adaptive sampling, gpu/adaptive.py).  Everything else per request is a uniform.
#ifndef SKIP_EMPTY
#define SKIP_EMPTY 1
#endif
#ifndef PREINTEGRATE
#define PREINTEGRATE 1
#endif
#ifndef JITTER
#define JITTER 1
#endif
#ifndef LOCAL_X
#define LOCAL_X 8
#define LOCAL_Y 8
#endif
#ifdef PIXEL_LIST
#undef LOCAL_X
#undef LOCAL_Y
#define LOCAL_X 64
#define LOCAL_Y 1
#endif
layout(local_size_x = LOCAL_X, local_size_y = LOCAL_Y) in;

#include "volume.glsl"
#include "illumination.glsl"
#include "shading.glsl"
#include "labels.glsl"

layout(rgba8, binding = 0) writeonly uniform image2D u_image;
uniform sampler2D u_preint;          // (front t, back t) -> rgb * alpha, alpha of a segment of u_step_mm
uniform usampler3D u_occupancy;      // per leap block (u_block voxels, gpu/blocks.py leap_block): distance in
                                     // blocks to the nearest occupied one (0 = occupied)

uniform ivec2 u_size;
uniform int u_first_row;             // the band of rows this dispatch covers starts here
uniform vec3 u_eye_world;
uniform vec3 u_right_world, u_up_world, u_forward_world;
uniform vec2 u_half;                 // image-plane half size (tan or mm)
uniform bool u_orthographic;
uniform vec3 u_clip_min_tex, u_clip_max_tex;
uniform vec3 u_occupied_min_tex, u_occupied_max_tex;  // box of the blocks the TF makes visible
uniform float u_step_mm;
uniform uint u_seed;
uniform vec2 u_pixel_offset;          // the ray's place in its pixel, from the centre (averaged passes)
uniform ivec3 u_volume_size;
uniform int u_block;                 // the leap blocks' edge (voxels)
uniform vec4 u_background;
uniform float u_exposure;            // multiplies the composited colour (Shading.exposure)
uniform vec3 u_unoccluded_light;     // HAS_COMBINED: light where no illumination is stored

#ifdef PIXEL_LIST
// The pixels to cast (x | y << 16, y up as px below), in the order gpu/adaptive.py gives them
// (each 8 consecutive ones close together: one llvmpipe SIMD vector), and their colours (RGBA8).
layout(std430, binding = 3) readonly buffer PixelList { uint u_pixels[]; };
layout(std430, binding = 4) writeonly buffer PixelColours { uint u_colours[]; };
uniform int u_first_pixel, u_pixel_count;  // this dispatch's part of the list
#endif

#ifndef OPAQUE_ALPHA
#define OPAQUE_ALPHA 0.995
#endif
// Early ray termination: measured at 0.99 / 0.98 / 0.95 on llvmpipe (issue 19), the gain was
// within the shared machine's noise (0.9-1.2x) for up to 12 grey levels of change: kept.
const float OPAQUE = OPAQUE_ALPHA;

#ifdef COUNT_SAMPLES
// Per pixel: (samples fetched, samples leapt over, occupancy lookups, loop
// iterations) and (shaded samples, samples in the clip box, samples from the
// occupied box's entry to the ray's end, 1 if the ray ended opaque).
layout(rgba32ui, binding = 1) writeonly uniform uimage2D u_counts;
layout(rgba32ui, binding = 2) writeonly uniform uimage2D u_counts_span;
uvec4 counts = uvec4(0u), counts_span = uvec4(0u);
#define COUNT(v, i, n) v[i] += uint(n)
#else
#define COUNT(v, i, n)
#endif

#ifdef PRELIT
// r = the volume's value, g = the light / u_light_scale (a converged state's
// light baked per voxel): one fetch gives a sample's value and its light.
uniform sampler3D u_prelit;
uniform float u_light_scale;
vec2 value_and_light(vec3 p_tex) { return texture_filtered(u_prelit, p_tex).rg; }
// (The value alone, after a leap, is read from the R16 volume: measured faster.)
#else
vec2 value_and_light(vec3 p_tex) { return vec2(sample_value(p_tex), 0.0); }
#endif


// PCG hash: deterministic per pixel and seed (refinement step N reproducible).
uint pcg(uint v) {
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}
float jitter_at(ivec2 px) {
    return float(pcg(uint(px.x) + pcg(uint(px.y) + pcg(u_seed)))) / 4294967296.0;
}

// The leap block of p (the clamp keeps samples just outside the box in an edge block).  In
// floats: an integer division by u_block is a scalar division per lane on llvmpipe, and a
// sample a rounding away from a face reads no voxel beyond the apron of either block.
ivec3 skip_block(vec3 p_tex) {
    return ivec3(clamp(p_tex, 0.0, 0.99999) * (vec3(u_volume_size) / float(u_block)));
}

// Distance along the ray from p to the exit of the cube of blocks
// [b - r, b + r] (world units); r = 0: the block itself.  inv_dir_tex: 1 / the ray's direction.
float cube_exit(vec3 p_tex, vec3 inv_dir_tex, ivec3 b, int r) {
    vec3 bsize_tex = float(u_block) / vec3(u_volume_size);
    vec3 lo = vec3(b - r) * bsize_tex;
    vec3 hi = vec3(b + r + 1) * bsize_tex;
    vec3 t = max((lo - p_tex) * inv_dir_tex, (hi - p_tex) * inv_dir_tex);
    return min(min(t.x, t.y), t.z);
}

vec4 classify(float t_front, float t_back, float step_mm) {
    // Returns premultiplied colour and opacity of one segment.
    if (PREINTEGRATE == 1) {
        // The table is built for this frame's step (VolumeGPU.alpha_table).
        return texture(u_preint, table_coord(vec2(t_front, t_back), vec2(float(PREINT_SIZE))));
    }
    vec4 s = tf_lookup(t_back);
    float alpha = 1.0 - exp(-s.a * step_mm);
    return vec4(s.rgb * alpha, alpha);
}

#ifdef GRADIENT_OPACITY
// A segment's extinction times the gradient opacity at p_tex, its midpoint (include/volume.glsl
// gradient_factor(); the gradient texture's magnitude): opacity 1 - (1 - a)^g, colour kept.
vec4 gradient_weighted(vec4 seg, vec3 p_tex) {
    float g = gradient_factor(texture_filtered(u_gradient, p_tex).w);
    float a = g > 0.0 ? 1.0 - pow(max(1.0 - seg.a, 1e-30), g) : 0.0;
    return seg * (a / seg.a);
}
#endif

// mode_light() at a sample: from the pre-lit volume, the baked atlas, or its terms.
vec3 sample_light(vec3 p_tex, float prelit_light) {
#if defined(PRELIT)
    return vec3(prelit_light * u_light_scale);
#elif defined(HAS_COMBINED)
    // Branch-free: a sample in a block without illumination storage gets the
    // light of unoccluded space (such samples are rare: the skip blocks nest
    // inside the illumination blocks).
    vec3 baked;
    bool stored = combined_at(p_tex, baked);
    return stored ? baked : u_unoccluded_light;
#else
    return mode_light_at(p_tex);
#endif
}

// [t_near, t_far] of the ray inside a box given in texture coordinates.
vec2 box_span(vec3 origin, vec3 inv_dir, vec3 lo_tex, vec3 hi_tex) {
    vec3 ta = ((lo_tex - 0.5) * u_extent_mm - origin) * inv_dir;
    vec3 tb = ((hi_tex - 0.5) * u_extent_mm - origin) * inv_dir;
    float near = max(max(min(ta.x, tb.x), min(ta.y, tb.y)), max(min(ta.z, tb.z), 0.0));
    float far = min(min(max(ta.x, tb.x), max(ta.y, tb.y)), max(ta.z, tb.z));
    return vec2(near, far);
}

// ---------------------------------------------------------------- a frame's path
// main() runs the stages in order: entry (the pixel's ray and its span in the clip and occupied
// boxes), march (the sample loop with empty-space leaping), and per sample shade and composite;
// composite_end() and the output then give the pixel its colour.  The composite stage is the
// hook the projection modes change (COMPOSITE: front-to-back over for dvr, max for mip, min for
// minip, a sum for average); the march is the same for all of them.

// The pixel this invocation casts; false: none (outside the image or past the list).
bool invocation_pixel(out ivec2 px, out int item) {
    item = 0;
#if defined(PIXEL_LIST)
    item = u_first_pixel + int(gl_GlobalInvocationID.x);
    if (item >= u_pixel_count) return false;
    px = ivec2(int(u_pixels[item] & 0xFFFFu), int(u_pixels[item] >> 16u));
#elif LOCAL_X == 8 && LOCAL_Y == 8
    // A work group covers an 8x8 tile of pixels.  llvmpipe runs 8 consecutive
    // invocations in one SIMD vector, so each 8 of them take a 4x2 block (not
    // a row of 8): their rays stay closer together and diverge less (5 % of a
    // 512^2 frame, 9 % of a 256^2 one).  A bijection on the tile: any GPU warp works.
    uint li = gl_LocalInvocationIndex;
    uint lane = li & 7u, vec = li >> 3u;
    ivec2 in_tile = ivec2(int((lane & 3u) + 4u * (vec & 1u)), int((lane >> 2u) + 2u * (vec >> 1u)));
    px = ivec2(gl_WorkGroupID.xy) * ivec2(LOCAL_X, LOCAL_Y) + in_tile + ivec2(0, u_first_row);
#else
    px = ivec2(gl_GlobalInvocationID.xy) + ivec2(0, u_first_row);
#endif
    return px.x < u_size.x && px.y < u_size.y;
}

// ------------------------------------------------ entry
struct Ray {
    vec3 origin, dir;   // world (mm)
    float t0, t1;       // samples lie in [t0, t1): the clip box's span (t0 fixes the sample grid),
                        // dvr: t1 cut at the occupied box's exit
    float t_occupied;   // dvr: where the occupied box starts (the first sample is taken there)
    vec4 cut;           // the crop plane the ray enters through: its normal (world, towards the
                        // eye) and two voxels (mm) along it, the depth it shades alone; w 0: none
};

// The crop plane a ray enters the clip box through (near: where), as `Ray.cut`.  A face of the
// volume itself, or a ray that starts inside the box, is no cut.
vec4 cut_entry(vec3 origin, vec3 inv_dir, float near) {
    vec3 ta = ((u_clip_min_tex - 0.5) * u_extent_mm - origin) * inv_dir;
    vec3 tb = ((u_clip_max_tex - 0.5) * u_extent_mm - origin) * inv_dir;
    vec3 t_in = min(ta, tb);
    int axis = t_in.x >= t_in.y && t_in.x >= t_in.z ? 0 : (t_in.y >= t_in.z ? 1 : 2);
    bool from_below = inv_dir[axis] > 0.0;  // entering through the box's lower face on that axis
    bool is_cut = near > 0.0 && (from_below ? u_clip_min_tex[axis] > 0.0 : u_clip_max_tex[axis] < 1.0);
    if (!is_cut) return vec4(0.0);
    vec3 n = vec3(0.0);
    n[axis] = from_below ? -1.0 : 1.0;
    vec3 voxel_mm = u_extent_mm / vec3(textureSize(u_volume, 0));
    return vec4(n, 2.0 * voxel_mm[axis]);
}

Ray entry(ivec2 px) {
    Ray ray;
    vec2 ndc = (vec2(px) + 0.5 + u_pixel_offset) / vec2(u_size) * 2.0 - 1.0;
    if (u_orthographic) {
        ray.origin = u_eye_world + ndc.x * u_half.x * u_right_world + ndc.y * u_half.y * u_up_world;
        ray.dir = u_forward_world;
    } else {
        ray.origin = u_eye_world;
        ray.dir = normalize(u_forward_world + ndc.x * u_half.x * u_right_world + ndc.y * u_half.y * u_up_world);
    }
    // Intersect the clip box (world): it fixes the sample grid.
    vec3 inv = 1.0 / ray.dir;
    vec2 span = box_span(ray.origin, inv, u_clip_min_tex, u_clip_max_tex);
    ray.t0 = span.x;
    ray.t1 = span.y;
    ray.t_occupied = span.x;
    ray.cut = cut_entry(ray.origin, inv, span.x);
#if COMPOSITE == 0
    // Samples outside the box of the occupied blocks see nothing: start and
    // stop there, on the same sample grid.
    vec2 occupied = SKIP_EMPTY == 1 ? box_span(ray.origin, inv, u_occupied_min_tex, u_occupied_max_tex) : span;
    ray.t1 = min(ray.t1, occupied.y);
    if (SKIP_EMPTY == 1 && any(greaterThan(u_occupied_min_tex, u_occupied_max_tex))) ray.t1 = ray.t0;  // nothing visible
    ray.t_occupied = occupied.x;
#endif
    COUNT(counts_span, 1, max(0.0, (span.y - span.x) / u_step_mm));
    return ray;
}

// ------------------------------------------------ composite (the modes' hook)
struct Composite {
    vec4 colour;        // dvr: premultiplied, front to back
    float value;        // mip / minip / average: the running max, min or sum of the values
    int samples;        // the values taken
};

Composite composite_begin() {
    return Composite(vec4(0.0), COMPOSITE == 3 ? 1.0 : 0.0, 0);  // normalised values: 1 is the largest
}

// dvr: one shaded segment (premultiplied) behind what is there; true once the ray is opaque.
bool composite_over(inout Composite c, vec4 segment) {
    c.colour += (1.0 - c.colour.a) * segment;
    return c.colour.a >= OPAQUE;
}

// The projection modes: one sample's value.
void composite_value(inout Composite c, float value) {
#if COMPOSITE == 1
    c.value = max(c.value, value);
#elif COMPOSITE == 3
    c.value = min(c.value, value);
#else
    c.value += value;
#endif
    c.samples += 1;
}

// The ray's colour and coverage (premultiplied).
vec4 composite_end(Composite c) {
#if COMPOSITE != 0
    return projected(COMPOSITE == 2 ? c.value / float(max(c.samples, 1)) : c.value, c.samples);
#else
    return c.colour;
#endif
}

// ------------------------------------------------ shade (dvr)
// The colour of one classified segment ending at p_tex, premultiplied: shaded at its midpoint,
// lit where its colour comes from.  `sigma_prev`: the extinction at its front (its
// predecessor's back), replaced by its own back's.
vec4 shade_segment(vec4 seg, vec2 prev, vec2 here, inout float sigma_prev, vec3 p_tex, vec3 dir_tex,
                   float step, vec3 half_dir) {
    // Shaded (gradient) at the segment's midpoint, not at its back end: the back end
    // made every picture darker the coarser the step (midpoint rule, O(step^2)).
    vec3 p_mid = p_tex - (0.5 * step) * dir_tex;
    // The light is read where the segment's colour comes from: the extinction-weighted
    // mean position of a segment whose extinction runs linearly from front to back
    // (the pre-integration table's model: mean extinction, no attenuation inside),
    // (sf + 2 sb) / 3 (sf + sb) of the way in.  A segment entering bone takes its
    // colour from its back (2/3), where the light has already fallen; the midpoint
    // read the brighter light outside (CT head, grazing light, FLIP against the
    // reference: lao 0.097 -> 0.092, lao_diffuse 0.085 -> 0.078, scattering 0.164 ->
    // 0.141; bench/quality.py).  One TF fetch a shaded sample.
    float sigma_here = tf_lookup(here.x).a, sigma_sum = sigma_prev + sigma_here;
    float s_light = sigma_sum > 0.0 ? (sigma_prev + 2.0 * sigma_here) / (3.0 * sigma_sum) : 0.5;
    sigma_prev = sigma_here;
    vec3 p_light = p_tex - ((1.0 - s_light) * step) * dir_tex;
#if defined(PRELIT) && (SHADING_MODE == MODE_LAO_DIFFUSE || SHADING_MODE == MODE_GLOBAL)
    // lao_diffuse fetches the gradient per sample anyway: its pre-lit LAO read inside
    // the segment too costs nothing measurable; global's pre-lit light (the shadow at
    // the volume's resolution) there keeps the accuracy of the per-sample lookup at 7 %
    // of a frame.  Both are closer to the reference than the ends' mix (bench/quality.py).
    // (lao and scattering keep the mix: the fetch costs them 10-15 % of a frame, for
    // FLIP 0.092 -> 0.076 and 0.141 -> 0.123 on the CT head.)
    float prelit_light = value_and_light(p_light).y;
#else
    float prelit_light = mix(prev.y, here.y, s_light);
#endif
    return vec4(shade(seg.rgb, seg.a, p_mid, half_dir, sample_light(p_light, prelit_light)), seg.a);
}

#ifdef LABELS
// The colour of a label's segment ending at p_tex (label_segment's, premultiplied), shaded as a
// surface of the volume is: the label field's normal in place of the gradient's, the mode's light
// at the segment's midpoint.
vec4 shade_label(vec4 lab, vec3 p_tex, vec3 dir_tex, float step, vec3 half_dir) {
    vec3 p_mid = p_tex - (0.5 * step) * dir_tex;
    vec3 n = label_normal(p_mid);
    label_surface = vec4(n, 1.0);
    // The light just outside the surface (LABEL_LIGHT_OFFSET voxels along the outward normal, -n): in
    // the middle of its own extinction an opaque surface had most of its light taken by itself.
    vec3 p_lit = p_mid - n * (LABEL_LIGHT_OFFSET / vec3(textureSize(u_label_field, 0)));
    vec3 rgb = shade(lab.rgb, lab.a, p_mid, half_dir, sample_light(p_lit, value_and_light(p_lit).y));
    label_surface = vec4(0.0);
    return vec4(rgb, lab.a);
}
#endif

// ------------------------------------------------ march
struct March {
    vec3 origin_tex, dir_tex;  // p_tex(t) = origin_tex + t * dir_tex
    vec3 inv_dir_tex;          // 1 / dir_tex, for the leaps' block exits
    float offset;       // the sample grid's place in a step (jitter)
    float k, t;         // sample k sits at t = t0 + (k + offset) * step
    vec2 prev;          // value_and_light() of the sample before
    float sigma_prev;   // the extinction at the next segment's front (0 after an unshaded one)
    bool was_skipping;
    float t_block_end;  // the occupancy is looked up once per block entered
};

March march_begin(Ray ray, ivec2 px) {
    March m;
    m.offset = JITTER == 1 ? jitter_at(px) : 0.5;
    m.dir_tex = ray.dir / u_extent_mm;
    m.inv_dir_tex = 1.0 / m.dir_tex;
    m.origin_tex = world_to_tex(ray.origin);
    // Sample k sits at t0 + (k + offset) * step, computed from k (not
    // accumulated) so skipping lands on exactly the same samples.
    m.k = 0.0;
#if COMPOSITE == 0
    m.k = max(0.0, floor((ray.t_occupied - ray.t0) / u_step_mm - m.offset));
#endif
    m.t = ray.t0 + (m.k + m.offset) * u_step_mm;
    m.prev = value_and_light(m.origin_tex + (m.t - u_step_mm) * m.dir_tex);
    m.sigma_prev = 0.0;
    m.was_skipping = false;
    m.t_block_end = -1.0;
    COUNT(counts_span, 2, max(0.0, (ray.t1 - m.t) / u_step_mm + 1.0));
    return m;
}

// Empty-space leaping (dvr), at the sample p_tex: true if it leapt over empty blocks to a later
// sample (m.t moved on: march from there).
bool leap(inout March m, Ray ray, vec3 p_tex) {
#if COMPOSITE == 0
    float step = u_step_mm;
    if (SKIP_EMPTY == 1 && m.t >= m.t_block_end) {
        ivec3 b = skip_block(p_tex);
        int empty_radius = int(texelFetch(u_occupancy, b, 0).r);
        COUNT(counts, 2, 1);
        // An empty block at distance r from any occupied one sits in a
        // cube of empty blocks (radius r - 1): leap to the first sample beyond it.
        float t_exit = m.t + cube_exit(p_tex, m.inv_dir_tex, b, max(empty_radius - 1, 0));
        if (empty_radius > 0) {
            COUNT(counts, 1, max(m.k + 1.0, ceil((t_exit - ray.t0) / step - m.offset + 1e-4)) - m.k);
            m.k = max(m.k + 1.0, ceil((t_exit - ray.t0) / step - m.offset + 1e-4));
            m.t = ray.t0 + (m.k + m.offset) * step;
            m.was_skipping = true;
            return true;
        }
        m.t_block_end = t_exit;
    }
    if (m.was_skipping) {
        m.prev = value_and_light(m.origin_tex + (m.t - step) * m.dir_tex);
        m.sigma_prev = 0.0;  // empty space before
        m.was_skipping = false;
    }
#endif
    return false;
}

// The samples of [t0, t1) front to back, each shaded and composited.
Composite march(Ray ray, ivec2 px) {
    Composite c = composite_begin();
    if (ray.t1 <= ray.t0) return c;
    // Blinn-Phong half vector: the view direction is the ray's, so once per ray.
    vec3 half_dir = normalize(u_light_world - ray.dir);
    March m = march_begin(ray, px);
    float step = u_step_mm;
#ifdef LABELS
    float cover_prev = 0.0;  // the labels' coverage at the sample before: none before the first
#endif
    while (m.t < ray.t1) {
        COUNT(counts, 3, 1);
        vec3 p_tex = m.origin_tex + m.t * m.dir_tex;
        if (leap(m, ray, p_tex)) {
#ifdef LABELS
            cover_prev = 0.0;  // the leap blocks include the labels' (LabelledTF): none leapt over
#endif
            continue;
        }
        COUNT(counts, 0, 1);
        vec2 here = value_and_light(p_tex);
#if COMPOSITE == 0
#ifdef LABELS
        // a label surface crossed in this segment, in front of the volume's matter of the segment
        float cover = label_cover(p_tex);
        vec4 lab = label_segment(cover_prev, cover, p_tex - (0.5 * step) * m.dir_tex);
        cover_prev = cover;
        if (lab.a > 0.0) {
            if (ray.cut.w > 0.0) cut_face = vec4(ray.cut.xyz, 1.0 - smoothstep(ray.cut.w, 2.0 * ray.cut.w, m.t - ray.t0));
            if (composite_over(c, shade_label(lab, p_tex, m.dir_tex, step, half_dir))) break;
        }
#endif
        vec4 seg = classify(m.prev.x, here.x, step);
#ifdef GRADIENT_OPACITY
        if (seg.a > 0.0) seg = gradient_weighted(seg, p_tex - (0.5 * step) * m.dir_tex);
#endif
        if (seg.a > 0.0) {
            COUNT(counts_span, 0, 1);
            if (ray.cut.w > 0.0) cut_face = vec4(ray.cut.xyz, 1.0 - smoothstep(ray.cut.w, 2.0 * ray.cut.w, m.t - ray.t0));
            if (composite_over(c, shade_segment(seg, m.prev, here, m.sigma_prev, p_tex, m.dir_tex, step,
                                                half_dir))) {
                COUNT(counts_span, 3, 1);
                break;
            }
        } else {
            m.sigma_prev = 0.0;
        }
#else
        composite_value(c, here.x);
#endif
        m.prev = here;
        m.k += 1.0;
        m.t = ray.t0 + (m.k + m.offset) * step;
    }
    return c;
}

// ------------------------------------------------ output
void main() {
    ivec2 px;
    int item;
    if (!invocation_pixel(px, item)) return;
    vec4 acc = composite_end(march(entry(px), px));
    // Exposure scales the rendered light (not the background, not the coverage).
    vec4 outc = vec4(acc.rgb * u_exposure + (1.0 - acc.a) * u_background.rgb * u_background.a,
                     acc.a + (1.0 - acc.a) * u_background.a);
#ifdef PIXEL_LIST
    u_colours[item] = packUnorm4x8(clamp(outc, 0.0, 1.0));
#else
    // Row 0 of the image is the top of the view.
    imageStore(u_image, ivec2(px.x, u_size.y - 1 - px.y), clamp(outc, 0.0, 1.0));
#endif
#ifdef COUNT_SAMPLES
    imageStore(u_counts, ivec2(px.x, u_size.y - 1 - px.y), counts);
    imageStore(u_counts_span, ivec2(px.x, u_size.y - 1 - px.y), counts_span);
#endif
}
