// ---- diffenv optics (docs/conventions.md section 3; the same formulas as diffenv.optics) ----
// GLSL refract's k: k < 0 is total internal reflection (refract returns vec3(0) there).
float refract_k(vec3 I, vec3 N, float eta) {
    float d = dot(N, I);
    return 1.0 - eta * eta * (1.0 - d * d);
}

// The lecture's Fresnel weight (its shader code; the slide's typeset formula has a typo):
// w = clamp(bias + scale * pow(1 + dot(N, I), power), 0, 1). pow's base is clamped at 0
// (GLSL pow is undefined for negative bases); pow(0, p) = 0 for p > 0, 1 for p = 0.
float fresnel_weight(vec3 I, vec3 N, float bias, float scale, float power) {
    float base = 1.0 + dot(N, I);
    float p = base > 0.0 ? pow(base, power) : (power == 0.0 ? 1.0 : 0.0);
    return clamp(bias + scale * p, 0.0, 1.0);
}

// The exact unpolarised Fresnel reflectance (docs/conventions.md section 3.8; diffenv.optics.fresnel_dielectric):
// eta = n_incident / n_transmitted; F = 1 at TIR, at grazing incidence and where a denominator vanishes.
float fresnel_dielectric(vec3 I, vec3 N, float eta) {
    float c = min(abs(dot(N, I)), 1.0);
    float ct2 = 1.0 - eta * eta * ((1.0 - c) * (1.0 + c));
    if (ct2 < 0.0) return 1.0;
    float ct = sqrt(ct2);
    float a = eta * c;
    float rs = a + ct != 0.0 ? (a - ct) / (a + ct) : 1.0;
    float rp = c + eta * ct != 0.0 ? (c - eta * ct) / (c + eta * ct) : 1.0;
    return 0.5 * (rs * rs + rp * rp);
}
