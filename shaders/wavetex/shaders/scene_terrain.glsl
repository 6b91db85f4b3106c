// Terrain: the elevation mesh's uv (pyrender TEXCOORD_0, [0, 1] over the image, uv.x =
// image column, uv.y = image row from the top) samples the 2D container; the value times
// wt_value_scale (1/255 for 8-bit sources) is an sRGB color, lit with Lambert in linear
// space (albedo = color^2.2). Gray (1-2 channel) images use channel 0.
in vec3 frag_normal;
in vec2 uv_0;
uniform float wt_value_scale;

void main() {
    vec4 s = wt_sample_lod(uv_0, wt_level) * wt_value_scale;
#if WT_CHANNELS < 3
    vec3 color = s.xxx;
#else
    vec3 color = s.xyz;
#endif
    vec3 albedo = pow(clamp(color, 0.0, 1.0), vec3(2.2));
    frag_color = wt_display(albedo * wt_lambert(normalize(frag_normal), frag_position));
}
