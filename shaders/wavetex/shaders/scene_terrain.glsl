// Terrain: the elevation mesh's uv (pyrender TEXCOORD_0, [0, 1] over the image, uv.x =
// image column, uv.y = image row from the top) samples the 2D container, coloured by
// WT_TERRAIN_COLOR (wavetex.client.scenes.terrain_color):
//   0 photos: value * wt_value_scale (1 / the type maximum) is an sRGB colour;
//   1 linear float images: albedo = value * wt_value_scale (the exposure);
//   2 other data: t = (value - wt_window.x) * wt_value_scale (1 / the window's width),
//     one channel through the hypsometric tint wt_tint(t), more as an sRGB colour.
// Gray (1-2 data channels) images use channel 0. The albedo is lit with Lambert in linear
// space, times wt_exposure, and written through the sRGB transfer (wt_display). Samples the
// sampler marks void (wt_valid) get WT_VOID_COLOR.
in vec3 frag_normal;
in vec2 uv_0;
uniform float wt_value_scale;
uniform vec2 wt_window;
uniform float wt_exposure;

void main() {
    vec4 s = wt_sample_lod(uv_0, wt_level);
#if WT_DATA_CHANNELS < 3
    vec3 value = s.xxx;
#else
    vec3 value = s.xyz;
#endif
#if WT_TERRAIN_COLOR == 0
    vec3 albedo = wt_srgb_decode(clamp(value * wt_value_scale, 0.0, 1.0));
#elif WT_TERRAIN_COLOR == 1
    vec3 albedo = max(value * wt_value_scale, 0.0);
#else
    vec3 t = clamp((value - wt_window.x) * wt_value_scale, 0.0, 1.0);
#if WT_DATA_CHANNELS < 3
    vec3 albedo = wt_srgb_decode(wt_tint(t.x));
#else
    vec3 albedo = wt_srgb_decode(t);
#endif
#endif
    if (!wt_valid(s)) albedo = wt_srgb_decode(WT_VOID_COLOR);
    vec3 radiance = albedo * wt_lambert(normalize(frag_normal), frag_position);
    frag_color = wt_display(radiance * wt_exposure);
}
