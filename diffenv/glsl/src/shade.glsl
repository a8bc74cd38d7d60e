// ---- diffenv.shading.shade, for one surface point ----
// Rays leaving a closed object (interfaces = 2; diffenv.shading.trace_through): the ray inside
// meets the surface, refracts out with 1/eta, or reflects internally (TIR) up to MAX_BOUNCES times.
vec3 through(vec3 origin, vec3 dir, float eta, out float weight) {
    float t_min = REL_EPS * OBJECT_SCALE;
    float inv_eta = eta != 0.0 ? 1.0 / eta : 1.0;
    weight = 1.0;
    vec3 pos = origin, cur = dir;
    for (int i = 0; i <= MAX_BOUNCES; ++i) {
        float t;
        vec3 nrm;
        if (!hit_object(pos, cur, t_min, t, nrm)) return cur;  // no exit found: leaves unbent
        vec3 N = -nrm;                                         // the facing (inward) normal
        if (refract_k(cur, N, inv_eta) >= 0.0) {
            if (exit_fresnel && (model == 3 || model == 4))
                weight *= 1.0 - fresnel_weight(cur, N, fresnel_bias, fresnel_scale, fresnel_power);
            return normalize(refract(cur, N, inv_eta));
        }
        pos = pos + t * cur;
        cur = reflect(cur, N);
    }
    if (tir_black) weight = 0.0;  // still trapped
    return cur;
}

// Refracted colour for one eta (n_incident / n_transmitted on this side); TIR takes `fallback`
// (the reflection) or black, by the TIR policy.
vec3 refraction_lookup(vec3 I, vec3 N, vec3 P, float eta, vec3 fallback) {
    if (refract_k(I, N, eta) < 0.0) return tir_black ? vec3(0.0) : fallback;
    vec3 T = refract(I, N, eta);
    if (interfaces == 2) {
        float w;
        vec3 out_dir = through(P, normalize(T), eta, w);
        return texture(env, out_dir).rgb * w;
    }
    return texture(env, T).rgb;
}

// I: unit ray direction; n_out: the outward normal; inside: the ray arrives from inside.
vec3 shade(vec3 I, vec3 n_out, bool inside, vec3 P) {
    vec3 N = inside ? -n_out : n_out;
    vec3 A = texture(env, reflect(I, N)).rgb;
    if (model == 1) return A;
    if (model == 5) return glossy_weight * A + (1.0 - glossy_weight) * phong(P, N, -I, ambient, diffuse, specular, shininess);
    vec3 eta = inside ? 1.0 / eta_ratio : eta_ratio;
    vec3 refr;
    if (eta_rgb) {
        refr = vec3(refraction_lookup(I, N, P, eta.r, A).r,
                    refraction_lookup(I, N, P, eta.g, A).g,
                    refraction_lookup(I, N, P, eta.b, A).b);
    } else {
        refr = refraction_lookup(I, N, P, eta.x, A);
    }
    if (model == 2) return refr;
    float w = fresnel_weight(I, N, fresnel_bias, fresnel_scale, fresnel_power);
    return w * A + (1.0 - w) * refr;
}
