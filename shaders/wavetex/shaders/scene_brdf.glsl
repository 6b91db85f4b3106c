// BRDF sphere: per fragment the local frame is n = the interpolated normal, tangent
// t = normalize(cross(wt_pole, n)) (along the parallels around wt_pole), b = cross(n, t).
// Each light adds f(wi, wo) * cos(theta_i) * radiance, f the container's value at
// wt_brdf_coords(wi, wo) (0 when wi or wo is at or below the horizon, as in the tables);
// the sum times wt_exposure is written through the sRGB transfer (wt_display).
in vec3 frag_normal;
uniform vec3 wt_pole;
uniform float wt_exposure;

void main() {
    vec3 n = normalize(frag_normal);
    vec3 t = cross(wt_pole, n);
    t = dot(t, t) > 1e-12 ? normalize(t) : normalize(cross(vec3(1.0, 0.0, 0.0), n));
    mat3 to_local = transpose(mat3(t, cross(n, t), n));
    vec3 wo = to_local * normalize(cam_pos - frag_position);
    vec3 sum = vec3(0.0);
    for (int i = 0; i < n_directional_lights + n_point_lights; ++i) {
        vec3 l;
        vec3 radiance = wt_light(i, frag_position, l);
        vec3 wi = to_local * l;
        if (wi.z <= WT_HORIZON || wo.z <= WT_HORIZON) continue;
        vec3 f = wt_sample_lod(wt_brdf_coords(wi, wo).WT_BRDF_SWIZZLE, wt_level).xyz;
        sum += f * wi.z * radiance;
    }
    frag_color = wt_display(sum * wt_exposure);
}
