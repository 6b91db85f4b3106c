// Directions -> BRDF table coordinates: the GLSL port of wavetex.encoder.brdf.brdf_coords.
// Local frame: z = normal, x = tangent; wi, wo unit vectors away from the surface.
// WT_BRDF_COORDS(a) (made by wavetex.client.scenes.brdf_coords_source from the table's
// extra["brdf"]) lists one wt_brdf_axis(...) per table axis in TEXTURE order (x = the last
// array axis), a = (theta_h, phi_h, theta_d, phi_d); unused components are 0.

// Polar angle of a unit vector: atan, accurate near the poles (acos is not, in float32).
float wt_theta(vec3 v) {
    return atan(length(v.xy), v.z);
}

// Rusinkiewicz angles (theta_h, phi_h, theta_d, phi_d): h = normalize(wi + wo),
// d = Ry(-theta_h) Rz(-phi_h) wi; phi in (-pi, pi].
vec4 wt_half_diff(vec3 wi, vec3 wo) {
    vec3 h = normalize(wi + wo);
    float theta_h = wt_theta(h);
    float phi_h = atan(h.y, h.x);
    float cp = cos(phi_h), sp = sin(phi_h), ct = cos(theta_h), st = sin(theta_h);
    vec3 r = vec3(cp * wi.x + sp * wi.y, cp * wi.y - sp * wi.x, wi.z);  // Rz(-phi_h) wi
    vec3 d = vec3(ct * r.x - st * r.z, r.y, ct * r.z + st * r.x);       // Ry(-theta_h) r
    return vec4(theta_h, phi_h, wt_theta(d), atan(d.y, d.x));
}

// u of one axis of n samples over [0, max]: periodic axes wrap to [0, 1), the others clamp
// the fractional sample index t (square spacing: t = n sqrt(angle / max)) to [0, n - 1].
float wt_brdf_axis(float angle, float n, float max_angle, bool square, bool periodic) {
    float x = angle / max_angle;
    if (periodic) return fract((fract(x) * n + 0.5) / n);
    float t = n * (square ? sqrt(max(x, 0.0)) : x);
    return (clamp(t, 0.0, n - 1.0) + 0.5) / n;
}

vec4 wt_brdf_coords(vec3 wi, vec3 wo) {
    vec4 a = wt_half_diff(wi, wo);
    return WT_BRDF_COORDS(a);
}
