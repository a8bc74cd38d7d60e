@@HEADER@@
// diffenv export: the lecture's @@MODEL@@ fragment program (@@DIALECT@@).
uniform vec3 eye;               // world-space eye position
uniform samplerCube env;
@@DECLS@@
in vec3 position;
in vec3 normal;
layout(location = 0) out vec4 frag_color;

@@OPTICS@@

@@REFRACTION_LOOKUP@@

void main() {
    vec3 n = normalize(normal);
    vec3 eye_to_point = normalize(position - eye);
    // diffenv: a back face is a ray arriving from inside: the facing normal (and 1/eta).
    bool inside = !gl_FrontFacing;
    if (inside) n = -n;
    vec3 reflected = reflect(eye_to_point, n);
    vec3 reflection = texture(env, reflected).rgb;
    float eta = inside ? 1.0 / eta_ratio : eta_ratio;
    vec3 refraction = refraction_lookup(eye_to_point, n, eta, reflection);
    float reflected_weight = fresnel_weight(eye_to_point, n, fresnel_bias, fresnel_scale, fresnel_power);
    frag_color = vec4(reflected_weight * reflection + (1.0 - reflected_weight) * refraction, 1.0);
}
