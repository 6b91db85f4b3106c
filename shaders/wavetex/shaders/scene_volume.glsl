// Volume: a ray march per pixel, front to back, drawn on one quad in front of the box
// (wavetex.client.scenes.march_quad) with premultiplied alpha (GL_ONE,
// GL_ONE_MINUS_SRC_ALPHA). The samples are where the pixel's ray meets the planes
// perpendicular to the view direction wt_forward at the depths (from wt_eye)
//   d_k = wt_far - (k + 0.5) * wt_spacing,   k = wt_steps - 1 .. 0  (nearest first)
// (where view-aligned slices would cut the ray: wavetex.client.scenes.view_depths). A
// sample is left out outside [0, 1]^3 (texture-order volume coordinates, wt_world_to_tex) and where the
// sampler marks it void (wt_valid); otherwise channel 0 goes through the transfer function
// (wavetex.client.scenes.transfer_function is the same in numpy):
//   v = clamp((value - window.x) / (window.y - window.x), 0, 1)
//   alpha = 1 - (1 - opacity * v^2) ^ spacing_ratio      (opacity per reference spacing)
//   color = exposure * mix(low_color, high_color, v)
// and is composited under what the nearer samples left: C += (1 - A) alpha color,
// A += (1 - A) alpha. Output (C, A).
//
// Skipping (unless WT_NO_SKIP is defined before this text):
// - uniform space: each sample also learns (wt_texel_stop) the block around it over which
//   the level is constant, the texel of the level where the tree walk stopped. Where the
//   filtered value cannot change (linear: all 2^3 corners of every point inside that
//   block, i.e. texel coordinates [lo + 0.5, hi - 0.5], the volume's edge open as the
//   corner clamp makes it; nearest: [lo, hi)), shrunk by WT_SKIP_MARGIN texels and cut to
//   the volume, the n samples the ray takes there all have this sample's value: they are
//   composited at once, exactly as n equal steps (A -> 1 - (1 - A)(1 - alpha)^n, C ->
//   C + (1 - A) color (1 - (1 - alpha)^n)); fully transparent or void ones add nothing.
// - early termination: the march ends once A >= wt_saturation; what it leaves out changes
//   each output channel by at most (1 - A) max(color, background) (the scene sets the
//   threshold so that this is below a quarter of a step of 255).
// WT_NO_SKIP: every sample walks, to the last (the unskipped march, for comparison).
// WT_VOLUME_STEPS: write the number of samples walked / 255 to red (alpha 1), for tests.
uniform mat4 wt_world_to_tex;
uniform vec2 wt_window;
uniform float wt_opacity;
uniform float wt_spacing_ratio;
uniform vec3 wt_low_color;
uniform vec3 wt_high_color;
uniform float wt_exposure;
uniform vec3 wt_eye;          // the camera position (world)
uniform vec3 wt_forward;      // the unit view direction (world)
uniform int wt_ortho;         // 1: parallel rays along wt_forward (orthographic camera)
uniform float wt_far;         // the depth of the box's farthest corner
uniform float wt_spacing;     // the depth between samples
uniform int wt_steps;         // samples along the depth range
uniform float wt_saturation;  // the opacity that ends a ray

#define WT_SKIP_MARGIN 1e-3

// Transfer function: (exposure * color, alpha) of a data value.
vec4 wt_transfer(float value) {
    float v = clamp((value - wt_window.x) / (wt_window.y - wt_window.x), 0.0, 1.0);
    float alpha = 1.0 - pow(1.0 - wt_opacity * v * v, wt_spacing_ratio);
    return vec4(mix(wt_low_color, wt_high_color, v) * wt_exposure, alpha);
}

#ifndef WT_NO_SKIP
// wt_sample_lod(uvw, level), the same arithmetic, and a box [lo, hi] (volume coordinates)
// around uvw over which the sample is known to keep its value (constant true) or to stay
// transparent (constant false: every tap at or below the window, so every blend of them
// too, the value transform being increasing); the box is empty (lo > hi on an axis) where
// neither is known. The taps' blocks, each cut to the smallest among them, tile the box
// `first .. end` around the 2^3 taps; a point keeps all its taps inside it over
// [first + 0.5, end - 0.5] (texel coordinates; nearest: the tap's block, [first, end)).
vec4 wt_sample_block(vec3 uvw, int level, out vec3 lo, out vec3 hi, out bool constant) {
    level = clamp(level, 0, WT_LEVELS);
    ivec4 size = wt_size(level);
    vec4 scale = vec4(WT_SHAPE) * exp2(float(level - WT_LEVELS));
    vec4 t = WT_PAD(uvw) * scale;
    int k = level;  // log2 of the smallest block's side (texels)
#if WT_LINEAR
    t -= 0.5;
    vec4 low = floor(t);
    vec4 f = t - low;
    vec4 value = vec4(0.0);
    vec4 first_tap;
    constant = true;
    float highest = -1e30;  // the largest tap, channel 0, source units
    for (int c = 0; c < WT_Z; ++c) {
        ivec4 corner = (ivec4(c) >> ivec4(0, 1, 2, 3)) & 1;
        float w = 1.0;
        for (int i = WT_DIMS - 1; i >= 0; --i) w *= corner[i] == 1 ? f[i] : 1.0 - f[i];
        int s;
        vec4 v = wt_texel_stop(clamp(ivec4(low) + corner, ivec4(0), size - 1), level, s);
        value += w * v;
        k = min(k, level - s);
        if (c == 0) first_tap = v;
        constant = constant && v == first_tap;
        highest = max(highest, wt_to_output(v).x);
    }
    ivec3 first = (clamp(ivec3(low.xyz), ivec3(0), size.xyz - 1) >> k) << k;
    ivec3 end = min(((clamp(ivec3(low.xyz) + 1, ivec3(0), size.xyz - 1) >> k) + 1) << k, size.xyz);
    float inset = 0.5;
#else
    ivec4 texel = clamp(ivec4(floor(t)), ivec4(0), size - 1);
    int stop;
    vec4 value = wt_texel_stop(texel, level, stop);
    k = level - stop;
    ivec3 first = (texel.xyz >> k) << k;
    ivec3 end = min(first + (1 << k), size.xyz);
    constant = true;
    float highest = wt_to_output(value).x;
    float inset = 0.0;
#endif
    vec3 a = vec3(first) + inset + WT_SKIP_MARGIN;
    vec3 b = vec3(end) - inset - WT_SKIP_MARGIN;
    // the clamp at the volume's edge keeps the taps inside: open there (cut to [0, 1])
    a = mix(a, vec3(-1e30), equal(first, ivec3(0)));
    b = mix(b, vec3(1e30), equal(end, size.xyz));
    vec3 margin = WT_SKIP_MARGIN / scale.xyz;
    lo = max(a / scale.xyz, margin);
    hi = min(b / scale.xyz, 1.0 - margin);
    if (!constant && highest > wt_window.x) hi = lo - 1.0;  // nothing known
    return wt_to_output(value);
}
#endif

void main() {
    // position at depth d along this pixel's ray: o + r d (volume coordinates)
    float d0 = dot(frag_position - wt_eye, wt_forward);
    vec3 ray = wt_ortho == 1 ? wt_forward : (frag_position - wt_eye) / d0;
    mat3 to_tex = mat3(wt_world_to_tex);
    vec3 r = to_tex * ray;
    vec3 o = (wt_world_to_tex * vec4(frag_position - ray * d0, 1.0)).xyz;
    // the depths inside [0, 1]^3 (slabs), widened by a sample; each sample is tested again
    vec3 safe = mix(r, vec3(1e-20), equal(r, vec3(0.0)));
    vec3 t0 = -o / safe, t1 = (1.0 - o) / safe;
    float enter = max(max(min(t0.x, t1.x), min(t0.y, t1.y)), min(t0.z, t1.z));
    float leave = min(min(max(t0.x, t1.x), max(t0.y, t1.y)), max(t0.z, t1.z));
    float steps = float(wt_steps);
    int k_lo = int(clamp(floor((wt_far - leave) / wt_spacing - 0.5), 0.0, steps));
    int k_hi = int(clamp(ceil((wt_far - enter) / wt_spacing - 0.5), -1.0, steps - 1.0));
    vec4 acc = vec4(0.0);
    int walked = 0;
    int k = k_hi;
    while (k >= k_lo) {  // k falls by n >= 1 each time round
        float d = wt_far - (float(k) + 0.5) * wt_spacing;
        vec3 uvw = o + r * d;
        int n = 1;
        if (all(greaterThanEqual(uvw, vec3(0.0))) && all(lessThanEqual(uvw, vec3(1.0)))) {
            walked += 1;
#ifdef WT_NO_SKIP
            vec4 s = wt_sample_lod(uvw, wt_level);
#else
            vec3 lo, hi;
            bool constant;
            vec4 s = wt_sample_block(uvw, wt_level, lo, hi, constant);
            if (all(greaterThanEqual(uvw, lo)) && all(lessThanEqual(uvw, hi))) {
                // the depth where the ray leaves [lo, hi]: the samples before it are alike
                vec3 out_at = mix((lo - o) / safe, (hi - o) / safe, greaterThan(r, vec3(0.0)));
                out_at = mix(out_at, vec3(1e30), equal(r, vec3(0.0)));
                float last = min(min(out_at.x, out_at.y), out_at.z);
                float k_last = clamp(ceil((wt_far - last) / wt_spacing - 0.5), 0.0, float(k));
                n = max(k - max(int(k_last), k_lo) + 1, 1);
            }
#endif
            if (wt_valid(s)) {
                vec4 c = wt_transfer(s.x);
                if (n == 1) {
                    acc += (1.0 - acc.a) * vec4(c.rgb * c.a, c.a);
                } else if (c.a > 0.0) {
                    float keep = pow(1.0 - c.a, float(n));
                    acc.rgb += (1.0 - acc.a) * (1.0 - keep) * c.rgb;
                    acc.a = 1.0 - (1.0 - acc.a) * keep;
                }
            }
#ifndef WT_NO_SKIP
            if (acc.a >= wt_saturation) break;
#endif
        }
        k -= n;
    }
#ifdef WT_VOLUME_STEPS
    frag_color = vec4(float(walked) / 255.0, 0.0, 0.0, 1.0);
#else
    frag_color = acc;
#endif
}
