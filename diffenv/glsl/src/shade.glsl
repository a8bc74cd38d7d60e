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

// The dielectric's chain inside the object (interfaces = 2; diffenv.dielectric.dielectric_chain):
// at each of at most MAX_BOUNCES + 1 hits the exiting ray carries 1 - F of the weight w out to
// the environment and the internal reflection carries F on; the rest takes the TIR policy.
// inv_eta is the ratio a ray inside sees (n_inside / n_outside).
vec3 dielectric_chain(vec3 pos, vec3 cur, float w, float inv_eta) {
    float t_min = REL_EPS * OBJECT_SCALE;
    vec3 acc = vec3(0.0);
    for (int i = 0; i <= MAX_BOUNCES; ++i) {
        float t;
        vec3 nrm;
        if (!hit_object(pos, cur, t_min, t, nrm)) return acc + w * texture(env, cur).rgb;  // no surface ahead: leaves unbent
        vec3 N = -nrm;                                                                    // the facing (inward) normal
        float F = fresnel_dielectric(cur, N, inv_eta);
        if (F < 1.0) acc += w * (1.0 - F) * texture(env, normalize(refract(cur, N, inv_eta))).rgb;
        w *= F;
        pos = pos + t * cur;
        cur = reflect(cur, N);
    }
    return tir_black ? acc : acc + w * texture(env, cur).rgb;
}

// The dielectric model for one eta (diffenv.dielectric.shade_dielectric): eta is the ratio on
// this side (n_incident / n_transmitted), `inside` whether the ray arrives from inside.
vec3 dielectric(vec3 I, vec3 N, bool inside, vec3 P, float eta, vec3 reflection) {
    float F = fresnel_dielectric(I, N, eta);
    vec3 T = F < 1.0 ? normalize(refract(I, N, eta)) : vec3(0.0);  // no transmitted light at TIR
    vec3 refraction = F < 1.0 ? texture(env, T).rgb : vec3(0.0);
    if (interfaces == 1) return F * reflection + (1.0 - F) * refraction;
    // From outside the reflection leaves and the refraction enters (the chain sees 1/eta); from
    // inside the refraction leaves and the reflection stays in (the chain sees this eta).
    if (inside) return (1.0 - F) * refraction + dielectric_chain(P, reflect(I, N), F, eta);
    return F * reflection + (F < 1.0 ? dielectric_chain(P, T, 1.0 - F, eta != 0.0 ? 1.0 / eta : 1.0) : vec3(0.0));
}

// I: unit ray direction; n_out: the outward normal; inside: the ray arrives from inside.
vec3 shade(vec3 I, vec3 n_out, bool inside, vec3 P) {
    vec3 N = inside ? -n_out : n_out;
    vec3 A = texture(env, reflect(I, N)).rgb;
    if (model == 1) return A;
    if (model == 6) {
        vec3 e = inside ? 1.0 / eta_ratio : eta_ratio;
        if (!eta_rgb) return dielectric(I, N, inside, P, e.x, A);
        return vec3(dielectric(I, N, inside, P, e.r, A).r, dielectric(I, N, inside, P, e.g, A).g, dielectric(I, N, inside, P, e.b, A).b);
    }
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
