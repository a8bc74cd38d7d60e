// Refraction lookup along refract(I, N, eta); @@TIR_COMMENT@@.
vec3 refraction_lookup(vec3 I, vec3 N, float eta, vec3 fallback) {
    if (refract_k(I, N, eta) < 0.0) return @@TIR_COLOR@@;
    return texture(env, refract(I, N, eta)).rgb;
}
