// Appended to the sampler: pixel (x, y) samples uv = ((x, y) + 0.5 + wt_quad_offset) /
// wt_quad_size: the pixel centre over the whole texture, or, with wt_quad_size = (width,
// height) / region extent and wt_quad_offset = region origin * wt_quad_size, over a region
// (offset 0, the default: the whole texture); 3D datasets at uv.z = wt_quad_zw.x, 4D at
// (uv.z, uv.w) = wt_quad_zw. wt_quad_level < 0: the automatic level, wt_auto_level(uv).
uniform vec2 wt_quad_size;
uniform vec2 wt_quad_offset;
uniform vec2 wt_quad_zw;
uniform int wt_quad_level;
out vec4 wt_quad_color;

void main() {
    vec2 uv2 = (gl_FragCoord.xy + wt_quad_offset) / wt_quad_size;
#if WT_DIMS == 1
    float uv = uv2.x;
#elif WT_DIMS == 2
    vec2 uv = uv2;
#elif WT_DIMS == 3
    vec3 uv = vec3(uv2, wt_quad_zw.x);
#else
    vec4 uv = vec4(uv2, wt_quad_zw);
#endif
    wt_quad_color = wt_sample_lod(uv, wt_quad_level < 0 ? wt_auto_level(uv) : wt_quad_level);
}
