// wavetex sampler, container format version 3 and later (docs/format.md; 5: fine levels).
//
//   vec4 wt_sample(WT_VEC uv)                 the finest level, filter WT_LINEAR
//   vec4 wt_sample_lod(WT_VEC uv, int level)  level 0..WT_LEVELS (clamped)
//   vec4 wt_sample_auto(WT_VEC uv)            the level wt_auto_level(uv) (fragment shaders)
//   int wt_auto_level(WT_VEC uv)              the finest level with at most one texel per
//                                             pixel, from screen-space derivatives (mipmaps
//                                             for free), at most WT_MAX_LEVEL (the uploaded)
//   vec4 wt_texel_stop(ivec4 t, int level, out int stop)
//                                             the coded value of integer texel t of a
//                                             level (as wt_texel) and the coarsest level
//                                             stop <= level over whose texel around t the
//                                             level is constant (see wt_texel_stop below)
//   bool wt_valid(vec4 v)                     false where a sample is void (nodata): the
//                                             mask component v[WT_MASK_CHANNEL] < 0.5;
//                                             always true without nodata (WT_MASK_CHANNEL -1)
//
// The wt_sample* functions return the data components (.x .. WT_DATA_CHANNELS - 1) in
// source units: the color inverse, then the value transform's inverse (WT_ASINH: x =
// (exp(y + WT_LOG_SCALE) - exp(WT_LOG_SCALE - y)) / 2, WT_LOG_SCALE = ln s). The mask
// component is left as walked (1 valid, 0 void, blended by the linear filter): test it
// with wt_valid. The linear filter blends in the coded domain, before the inverse.
//
// WT_NO_EARLY_EXIT (defined before this text) makes the walk go on through the zero group
// (which adds 0) instead of stopping at a node without children: the same values, for
// measuring what the early exit saves (not with WT_PAGED).
//
// WT_PAGED (wavetex.shaders.defines(paging=...)) reads the node textures as page caches
// through one page-table fetch per node level (wt_page_table; see wt_slot below): where
// a node's page is not resident the walk stops there and returns the exact value of the
// deepest resident level (stop = that level), never garbage. WT_FEEDBACK (needs image
// load/store: GLSL 4.20, or 3.30 with GL_ARB_shader_image_load_store) also marks in
// wt_feedback every page the frame read and every absent one it needed. Without
// WT_PAGED (the default) the sampler is the unpaged one, GLSL ES 3.00 included.
//
// WT_FINE_LEVELS > 0 (format version 5, u8 only): node levels WT_FINE_LEVEL .. (counted
// from b) hold their coefficients at 4 bits in wt_fine[f] (usampler2D, R8UI..RGBA8UI):
// fine row i >= WT_FINE_START is nibble (j & 1) of texel j >> 1, j = i - WT_FINE_START, a
// two's complement q in [-8, 7], value = float(q) * the same wt_scales entry as the 8-bit
// texture of its class. Compiled out (#if) when WT_FINE_LEVELS is 0; not with WT_PAGED.
//
// WT_VEC is float, vec2, vec3 or vec4 for 1-4 dimensions. uv is in texture order
// (uv.x = the last array axis), normalized so that [0, 1] spans the valid extent. The C
// channels come back in .x, .y, ...; components past C are what GL fills in (0, 0, 1).
// wavetex.shaders.sampler_source() puts the #version line and the WT_ defines of one
// container before this text, the facts of the format among them (WT_WORD_BITS nodes per
// child word, WT_WORD_SHIFT its log2, WT_FIRST_GROUP, WT_OPPONENT_INVERSE). Every global
// name starts with wt_ (macros: WT_).

#ifdef GL_ES
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp sampler3D;
precision highp isampler2D;
precision highp usampler2D;
#endif

#if !defined(GL_ES) && __VERSION__ >= 400
#define WT_PRECISE precise
#else
#define WT_PRECISE
#endif

#if (!defined(GL_ES) && __VERSION__ >= 400) || (defined(GL_ES) && __VERSION__ >= 310)
#define wt_popcount(x) bitCount(x)
#else
int wt_popcount(uint x) {
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    return int((((x + (x >> 4)) & 0x0F0F0F0Fu) * 0x01010101u) >> 24);
}
#endif

#define WT_Z (1 << WT_DIMS)
#if WT_DIMS == 1
#define WT_VEC float
#define WT_PAD(uv) vec4(uv, 0.0, 0.0, 0.0)
#elif WT_DIMS == 2
#define WT_VEC vec2
#define WT_PAD(uv) vec4(uv, 0.0, 0.0)
#elif WT_DIMS == 3
#define WT_VEC vec3
#define WT_PAD(uv) vec4(uv, 0.0)
#else
#define WT_VEC vec4
#define WT_PAD(uv) (uv)
#endif

// Texels per axis of a level, texture order (axes past WT_DIMS: 1).
ivec4 wt_size(int level) {
    int k = WT_LEVELS - level;
    return (WT_SHAPE + ((1 << k) - 1)) >> k;
}

// ---- base pyramid: level L (0..WT_BASE_LEVELS) is texture wt_base[L] ----
#if WT_DIMS == 3
#define WT_BASE_SAMPLER sampler3D
#else
#define WT_BASE_SAMPLER sampler2D
#endif
uniform WT_BASE_SAMPLER wt_base[WT_BASE_LEVELS + 1];

vec4 wt_base_fetch(WT_BASE_SAMPLER s, ivec4 p, ivec4 size) {
#if WT_DIMS == 1
    return texelFetch(s, ivec2(p.x, 0), 0);
#elif WT_DIMS == 2
    return texelFetch(s, p.xy, 0);
#elif WT_DIMS == 3
    return texelFetch(s, p.xyz, 0);
#else  // the atlas: array (i0, i1, i2, i3) = p.wzyx at x = i1*S3 + i3, y = i0*S2 + i2
    return texelFetch(s, ivec2(p.z * size.x + p.x, p.w * size.y + p.y), 0);
#endif
}

#define WT_BASE_CASE(i) if (level == i) return wt_base_fetch(wt_base[i], p, wt_size(i));
vec4 wt_base_texel(int level, ivec4 p) {
    WT_BASE_CASES
    return vec4(0.0);
}

// ---- the tree: node levels WT_BASE_LEVELS .. WT_LEVELS-1 ----
#if WT_NODE_LEVELS > 0
#if WT_QUANT_U8
#define WT_COEFF_SAMPLER isampler2D
#else
#define WT_COEFF_SAMPLER sampler2D
#endif
uniform WT_COEFF_SAMPLER wt_coeffs[WT_COEFF_TEXTURES];
#if !WT_QUANT_F32
// scale[level][first + i] of texture t at wt_scales[level * WT_COEFF_TEXTURES + t][i]
uniform vec4 wt_scales[WT_NODE_LEVELS * WT_COEFF_TEXTURES];
#endif

// Adds sign(j, q) * float(stored) * scale of the comps coefficients first.. held in x
// (coefficient k = channel * (2**n - 1) + j - 1) to the per-channel sums d, in k order.
void wt_terms(inout vec4 d, vec4 x, int t, int first, int comps, int l, int q) {
#if !WT_QUANT_F32
    vec4 scale = wt_scales[l * WT_COEFF_TEXTURES + t];
#endif
    for (int i = 0; i < comps; ++i) {
        int k = first + i;
#if WT_QUANT_F32
        float v = x[i];
#else
        WT_PRECISE float v = x[i] * scale[i];
#endif
        d[k / (WT_Z - 1)] += (wt_popcount(uint((k % (WT_Z - 1) + 1) & q)) & 1) == 0 ? v : -v;
    }
}

#ifdef WT_PAGED
// Paged residency: node rows in pages of 2**WT_PAGE_SHIFT; the node textures are page
// caches, page (slot) s in row s: node n of a resident page at (n mod page, s), its child
// word at ((n mod page) >> WT_WORD_SHIFT, s). wt_page_table: R32I, virtual page v at
// (v mod 2**WT_PAGE_TABLE_WIDTH_LOG2, v >> WT_PAGE_TABLE_WIDTH_LOG2), its slot or -1.
uniform isampler2D wt_page_table;
#ifdef WT_FEEDBACK
// R8UI, the page table's layout: 1 where the frame read a resident page, 2 where it
// needed an absent one (cleared to 0 by the client before the frame).
layout(r8ui) uniform writeonly highp uimage2D wt_feedback;
#endif
int wt_slot(int node) {
    int v = node >> WT_PAGE_SHIFT;
    if (v >= WT_PAGE_COUNT) return -1;  // a corrupt rank: stop as if absent
    ivec2 at = ivec2(v & ((1 << WT_PAGE_TABLE_WIDTH_LOG2) - 1), v >> WT_PAGE_TABLE_WIDTH_LOG2);
    int slot = texelFetch(wt_page_table, at, 0).x;
#ifdef WT_FEEDBACK
    imageStore(wt_feedback, at, uvec4(slot < 0 ? 2u : 1u));
#endif
    return slot;
}
#define WT_NODE_AT(node, slot) ivec2((node) & ((1 << WT_PAGE_SHIFT) - 1), slot)
#else
#define WT_NODE_AT(node, slot) ivec2((node) & ((1 << WT_TEXTURE_WIDTH_LOG2) - 1), (node) >> WT_TEXTURE_WIDTH_LOG2)
#endif

// Texture t covers coefficients first .. first+comps-1 of node levels b .. b+levels-1.
#define WT_COEFF(t, first, comps, levels) if (l < levels) wt_terms(d, vec4(texelFetch(wt_coeffs[t], at, 0)), t, first, comps, l, q);

#if WT_FINE_LEVELS > 0
#ifdef WT_PAGED
#error "the paged sampler does not read 4-bit fine levels (format 5) yet"
#endif
uniform usampler2D wt_fine[WT_FINE_TEXTURES];
// Fine texture f holds coefficients first .. first+comps-1 (scales: coefficient texture t)
// of fine levels 0 .. levels-1 (node levels b + WT_FINE_LEVEL ..): the nibble at `shift`
// (28 even row, 24 odd row) of each byte, sign-extended by the arithmetic shift.
#define WT_FINE(f, t, first, comps, levels) if (l - WT_FINE_LEVEL < levels) wt_terms(d, vec4((ivec4(texelFetch(wt_fine[f], at, 0)) << shift) >> 28), t, first, comps, l, q);
#endif

vec4 wt_details(int node, int slot, int l, int q) {
    ivec2 at = WT_NODE_AT(node, slot);
    vec4 d = vec4(0.0);
    WT_COEFF_CALLS
    return d;
}

#if WT_FINE_LEVELS > 0
// The same at a fine level l >= WT_FINE_LEVEL: row node is nibble (j & 1) of texel j >> 1.
vec4 wt_fine_details(int node, int l, int q) {
    vec4 d = vec4(0.0);
    int j = node - WT_FINE_START;
#ifdef WT_NO_EARLY_EXIT
    if (j < 0) return d;  // the zero group (rows 0 .. Z-1): no fine row, adds 0
#endif
    int texel = j >> 1;
    ivec2 at = ivec2(texel & ((1 << WT_TEXTURE_WIDTH_LOG2) - 1), texel >> WT_TEXTURE_WIDTH_LOG2);
    int shift = 28 - 4 * (j & 1);
    WT_FINE_CALLS
    return d;
}
#endif

#if WT_NODE_LEVELS > 1
uniform usampler2D wt_children;  // RG32UI per WT_WORD_BITS nodes: (child mask, set bits before)

// Row of child q of an inner node; q itself (in the zero group) when it has none.
int wt_child(int node, int slot, int q) {
#ifdef WT_PAGED
    ivec2 at = ivec2((node & ((1 << WT_PAGE_SHIFT) - 1)) >> WT_WORD_SHIFT, slot);
#else
    int w = node >> WT_WORD_SHIFT;
    ivec2 at = ivec2(w & ((1 << WT_CHILDREN_WIDTH_LOG2) - 1), w >> WT_CHILDREN_WIDTH_LOG2);
#endif
    uvec2 word = texelFetch(wt_children, at, 0).xy;
    uint bit = uint(node & (WT_WORD_BITS - 1));
    if (((word.x >> bit) & 1u) == 0u) return q;
    int rank = int(word.y) + wt_popcount(word.x & ((1u << bit) - 1u));
    return WT_FIRST_GROUP + WT_Z * rank + q;
}
#endif
#endif

// The value of texel t (integer, texture order) of a level, before the color transform,
// and where the walk stopped: stop is the coarsest level s <= level known to hold one value
// over the block of t, i.e. every texel of `level` inside the texel of level s that holds t
// has this value (for empty-space skipping). A walk that ends at a node of node level l
// without children: s = WT_BASE_LEVELS + l + 1 (the zero group adds nothing below); a
// walk to the end, or a level at or above the base: s = level. The same with
// WT_NO_EARLY_EXIT (the walk then goes on through the zero group; stop marks where it
// entered it). WT_PAGED, a walk that stops at an absent page of node level l: the value is
// level b + l's and s = WT_BASE_LEVELS + l (constant over what is resident now).
vec4 wt_texel_stop(ivec4 t, int level, out int stop) {
    stop = level;
#if WT_NODE_LEVELS > 0
    if (level > WT_BASE_LEVELS) {
        int shift = level - WT_BASE_LEVELS;
        ivec4 p = t >> shift;
        ivec4 s = wt_size(WT_BASE_LEVELS);
        vec4 value = wt_base_texel(WT_BASE_LEVELS, p);
        int node = WT_Z + ((p.w * s.z + p.z) * s.y + p.y) * s.x + p.x;
        int slot = 0;
#if WT_FINE_LEVELS > 0
        // the 8-bit levels, then the fine ones in a loop of their own: each level runs only
        // its own fetch (a renderer that runs both sides of a branch pays for one)
        bool done = false;
#define WT_COARSE_END min(shift, WT_FINE_LEVEL)
#else
#define WT_COARSE_END shift
#endif
        for (int l = 0; l < WT_COARSE_END; ++l) {
#ifdef WT_PAGED
            slot = wt_slot(node);
            if (slot < 0) {  // not resident: the exact value of level b + l
                stop = WT_BASE_LEVELS + l;
                break;
            }
#endif
            ivec4 bit = (t >> (shift - 1 - l)) & 1;
            int q = bit.x + 2 * bit.y + 4 * bit.z + 8 * bit.w;
            value += wt_details(node, slot, l, q);
#if WT_NODE_LEVELS > 1
            if (l + 1 == shift) break;
            bool inner = node >= WT_Z;
            node = wt_child(node, slot, q);
            if (inner && node < WT_Z) stop = WT_BASE_LEVELS + l + 1;
#if !defined(WT_NO_EARLY_EXIT) || defined(WT_PAGED)
            if (node < WT_Z) {  // the zero group adds nothing below
#if WT_FINE_LEVELS > 0
                done = true;
#endif
                break;
            }
#endif
#endif
        }
#if WT_FINE_LEVELS > 0
        for (int l = WT_FINE_LEVEL; l < shift && !done; ++l) {  // not WT_PAGED (#error above)
            ivec4 bit = (t >> (shift - 1 - l)) & 1;
            int q = bit.x + 2 * bit.y + 4 * bit.z + 8 * bit.w;
            value += wt_fine_details(node, l, q);
#if WT_NODE_LEVELS > 1
            if (l + 1 == shift) break;
            bool inner = node >= WT_Z;
            node = wt_child(node, slot, q);
            if (inner && node < WT_Z) stop = WT_BASE_LEVELS + l + 1;
#if !defined(WT_NO_EARLY_EXIT)
            if (node < WT_Z) break;  // the zero group adds nothing below
#endif
#endif
        }
#endif
        return value;
    }
#endif
    return wt_base_texel(level, t);
}

// The value of texel t (integer, texture order) of a level, before the color transform.
vec4 wt_texel(ivec4 t, int level) {
    int stop;
    return wt_texel_stop(t, level, stop);
}

// The walked (coded) value -> source units on the data components (see the header).
vec4 wt_to_output(vec4 value) {
#if WT_OPPONENT
    value.xyz = WT_OPPONENT_INVERSE * value.xyz;
#endif
#if WT_ASINH
    vec4 x = 0.5 * (exp(value + WT_LOG_SCALE) - exp(WT_LOG_SCALE - value));
    value = mix(value, x, lessThan(ivec4(0, 1, 2, 3), ivec4(WT_DATA_CHANNELS)));
#endif
    return value;
}

bool wt_valid(vec4 v) {
#if WT_MASK_CHANNEL >= 0
    return v[WT_MASK_CHANNEL] >= 0.5;
#else
    return true;
#endif
}

vec4 wt_sample_lod(WT_VEC uv, int level) {
    level = clamp(level, 0, WT_LEVELS);
    ivec4 size = wt_size(level);
    vec4 t = WT_PAD(uv) * (vec4(WT_SHAPE) * exp2(float(level - WT_LEVELS)));
#if WT_LINEAR
    t -= 0.5;
    vec4 lo = floor(t);
    vec4 f = t - lo;
    vec4 value = vec4(0.0);
    for (int c = 0; c < WT_Z; ++c) {
        ivec4 corner = (ivec4(c) >> ivec4(0, 1, 2, 3)) & 1;
        float w = 1.0;
        for (int i = WT_DIMS - 1; i >= 0; --i) w *= corner[i] == 1 ? f[i] : 1.0 - f[i];
        value += w * wt_texel(clamp(ivec4(lo) + corner, ivec4(0), size - 1), level);
    }
#else
    vec4 value = wt_texel(clamp(ivec4(floor(t)), ivec4(0), size - 1), level);
#endif
    return wt_to_output(value);
}

vec4 wt_sample(WT_VEC uv) {
    return wt_sample_lod(uv, WT_LEVELS);
}

// Derivatives exist in fragment shaders only: define WT_NO_DERIVATIVES before this text to
// include the sampler in another stage.
#ifndef WT_NO_DERIVATIVES
// Level h - ceil(log2 rho), rho the finest-level texels per pixel along the longer screen
// axis of the footprint (as texture() picks a mip level), clamped to 0..WT_MAX_LEVEL.
int wt_auto_level(WT_VEC uv) {
    vec4 texels = vec4(WT_SHAPE);
    vec4 dx = WT_PAD(dFdx(uv)) * texels;
    vec4 dy = WT_PAD(dFdy(uv)) * texels;
    float rho = max(length(dx), length(dy));
    // float rounding of the derivatives must not push an exact power of two over: 2^-10
    int k = rho > 1.0 ? int(ceil(log2(rho) - 1.0 / 1024.0)) : 0;
    return clamp(WT_LEVELS - k, 0, WT_MAX_LEVEL);
}

vec4 wt_sample_auto(WT_VEC uv) {
    return wt_sample_lod(uv, wt_auto_level(uv));
}
#endif
