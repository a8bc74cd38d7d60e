// Phong (diffenv.optics.phong): ambient + sum_lights color * (diffuse*max(N.L, 0)
// + specular*max(R.V, 0)^shininess), R = reflect(-L, N), specular only where N.L > 0.
const int NUM_LIGHTS = @@NUM_LIGHTS@@;
// xyz: position (w = 1, point light) or unit direction towards the light (w = 0, directional).
const vec4 LIGHT_VECTOR[@@NUM_LIGHTS@@] = vec4[@@NUM_LIGHTS@@](@@LIGHT_VECTORS@@);
const vec3 LIGHT_COLOR[@@NUM_LIGHTS@@] = vec3[@@NUM_LIGHTS@@](@@LIGHT_COLORS@@);
vec3 phong(vec3 P, vec3 N, vec3 V, vec3 ambient_c, vec3 diffuse_c, vec3 specular_c, float shininess_c) {
    vec3 color = ambient_c;
    for (int i = 0; i < NUM_LIGHTS; ++i) {
        vec3 to_light = LIGHT_VECTOR[i].w > 0.5 ? LIGHT_VECTOR[i].xyz - P : LIGHT_VECTOR[i].xyz;
        vec3 L = dot(to_light, to_light) > 0.0 ? normalize(to_light) : vec3(0.0);
        float ndl = dot(N, L);
        vec3 R = reflect(-L, N);
        float rv = max(dot(R, V), 0.0);
        float spec = ndl > 0.0 ? (rv > 0.0 ? pow(rv, shininess_c) : (shininess_c == 0.0 ? 1.0 : 0.0)) : 0.0;
        color += LIGHT_COLOR[i] * (diffuse_c * max(ndl, 0.0) + specular_c * spec);
    }
    return color;
}
