// Volume: one view-aligned slice per quad, blended back to front with premultiplied alpha
// (GL_ONE, GL_ONE_MINUS_SRC_ALPHA). Each fragment maps its world position to texture-order
// volume coordinates, discards outside [0, 1]^3 and where the sampler marks the sample void
// (wt_valid), samples channel 0 and applies the transfer function
// (wavetex.client.scenes.transfer_function is the same in numpy):
//   v = clamp((value - window.x) / (window.y - window.x), 0, 1)
//   alpha = 1 - (1 - opacity * v^2) ^ spacing_ratio      (opacity per reference spacing)
//   color = mix(low_color, high_color, v);  output (exposure * color * alpha, alpha)
uniform mat4 wt_world_to_tex;
uniform vec2 wt_window;
uniform float wt_opacity;
uniform float wt_spacing_ratio;
uniform vec3 wt_low_color;
uniform vec3 wt_high_color;
uniform float wt_exposure;

void main() {
    vec3 uvw = (wt_world_to_tex * vec4(frag_position, 1.0)).xyz;
    if (any(lessThan(uvw, vec3(0.0))) || any(greaterThan(uvw, vec3(1.0)))) discard;
    vec4 s = wt_sample_lod(uvw, wt_level);
    if (!wt_valid(s)) discard;
    float v = clamp((s.x - wt_window.x) / (wt_window.y - wt_window.x), 0.0, 1.0);
    float alpha = 1.0 - pow(1.0 - wt_opacity * v * v, wt_spacing_ratio);
    frag_color = vec4(mix(wt_low_color, wt_high_color, v) * alpha * wt_exposure, alpha);
}
