// The browser viewer's fragment shader (client/wavetex/client/web/viewer.js, GLSL ES 3.00),
// appended to the sampler as quad_fragment.glsl is: the same view (wt_quad_size,
// wt_quad_offset, wt_quad_zw, wt_quad_level; see there), with canvas row 0 at the top
// (array row 0, as `wavetex render` writes its PNG), then the display mapping of
// wavetex.encoder.display.to_pixels into the 8-bit canvas: colour = exposure * value
// (asinh(colour / wt_log_scale) when wt_log), (colour - lo) / (hi - lo), the sRGB transfer
// when wt_srgb, clamped; one data channel is grey, two are red and green; alpha = the
// fourth data channel / wt_alpha_peak (else 1), 0 where a sample is void (NaN, or the
// validity mask below 0.5).
uniform vec2 wt_quad_size;
uniform vec2 wt_quad_offset;
uniform vec2 wt_quad_zw;
uniform int wt_quad_level;
uniform float wt_canvas_height;
uniform float wt_lo;
uniform float wt_hi;
uniform float wt_exposure;
uniform float wt_alpha_peak;
uniform float wt_log_scale;
uniform bool wt_log;
uniform bool wt_srgb;
out vec4 wt_color;

vec3 wt_view_srgb(vec3 x) {
    x = clamp(x, 0.0, 1.0);
    return mix(1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, 12.92 * x,
               vec3(lessThanEqual(x, vec3(0.0031308))));
}

void main() {
    vec2 pixel = vec2(gl_FragCoord.x, wt_canvas_height - gl_FragCoord.y);
    vec2 uv2 = (pixel + wt_quad_offset) / wt_quad_size;
#if WT_DIMS == 1
    float uv = uv2.x;
#elif WT_DIMS == 2
    vec2 uv = uv2;
#elif WT_DIMS == 3
    vec3 uv = vec3(uv2, wt_quad_zw.x);
#else
    vec4 uv = vec4(uv2, wt_quad_zw);
#endif
    vec4 v = wt_sample_lod(uv, wt_quad_level);
    bool valid = wt_valid(v);
    vec3 colour = vec3(0.0);
    for (int c = 0; c < min(WT_DATA_CHANNELS, 3); ++c) {
        float x = isnan(v[c]) ? 0.0 : v[c];
        valid = valid && !isnan(v[c]);
        colour[c] = x;
    }
    colour *= wt_exposure;
    if (wt_log) colour = asinh(colour / wt_log_scale);
    colour = (colour - wt_lo) / (wt_hi - wt_lo);
    if (wt_srgb) colour = wt_view_srgb(colour);
    colour = clamp(colour, 0.0, 1.0);
#if WT_DATA_CHANNELS == 1
    colour = colour.rrr;
#elif WT_DATA_CHANNELS == 2
    colour.b = 0.0;
#endif
    float alpha = 1.0;
#if WT_DATA_CHANNELS == 4
    alpha = clamp((isnan(v.w) ? 0.0 : v.w) / wt_alpha_peak, 0.0, 1.0);
#endif
    wt_color = vec4(colour, valid ? alpha : 0.0);
}
