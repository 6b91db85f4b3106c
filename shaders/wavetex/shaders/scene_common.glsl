// Shared by the scene fragment shaders (wavetex.client.scenes), appended after the sampler.
// pyrender's Renderer sets these uniforms for its own mesh shader and sets them here too
// (same names): directional and point lights (spot lights are not used), ambient light and
// the camera position, all in world space. pyrender's mesh.vert writes frag_position.
struct DirectionalLight {
    vec3 color;
    float intensity;
    vec3 direction;  // the direction the light travels
};
struct PointLight {
    vec3 color;
    float intensity;  // radiance intensity / distance^2, as in pyrender
    float range;
    vec3 position;
};
uniform DirectionalLight directional_lights[WT_MAX_LIGHTS];
uniform PointLight point_lights[WT_MAX_LIGHTS];
uniform int n_directional_lights;
uniform int n_point_lights;
uniform vec3 ambient_light;
uniform vec3 cam_pos;
uniform int wt_level;  // the level wt_sample_lod reads (WT_LEVELS: the finest)

in vec3 frag_position;
out vec4 frag_color;

// Radiance arriving at p from light i of the directional lights, then the point lights
// (i - n_directional_lights), and the unit vector towards it.
vec3 wt_light(int i, vec3 p, out vec3 l) {
    if (i < n_directional_lights) {
        l = -normalize(directional_lights[i].direction);
        return directional_lights[i].color * directional_lights[i].intensity;
    }
    i -= n_directional_lights;
    vec3 to = point_lights[i].position - p;
    float d2 = dot(to, to);
    l = to * inversesqrt(d2);
    return point_lights[i].color * (point_lights[i].intensity / d2);
}

// Lambert: ambient + sum over lights of radiance * max(n . l, 0) (multiply by the albedo).
vec3 wt_lambert(vec3 n, vec3 p) {
    vec3 sum = ambient_light;
    for (int i = 0; i < n_directional_lights + n_point_lights; ++i) {
        vec3 l;
        vec3 radiance = wt_light(i, p, l);
        sum += radiance * max(dot(n, l), 0.0);
    }
    return sum;
}

// The sRGB transfer (IEC 61966-2-1, as wavetex.encoder.display.srgb_encode) of [0, 1]
// values, and its inverse (sRGB colours to linear albedo).
vec3 wt_srgb_encode(vec3 x) {
    x = clamp(x, 0.0, 1.0);
    return mix(1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, 12.92 * x, vec3(lessThanEqual(x, vec3(0.0031308))));
}
vec3 wt_srgb_decode(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(pow((c + 0.055) / 1.055, vec3(2.4)), c / 12.92, vec3(lessThanEqual(c, vec3(0.04045))));
}

// Linear radiance to the 8-bit framebuffer: clamped, through the sRGB transfer.
vec4 wt_display(vec3 linear) {
    return vec4(wt_srgb_encode(linear), 1.0);
}
