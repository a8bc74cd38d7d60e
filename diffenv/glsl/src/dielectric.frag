@@HEADER@@
// diffenv export: the @@MODEL@@ fragment program, one interface (@@DIALECT@@): the exact Fresnel
// reflectance F weights the reflection and 1 - F the refraction (docs/conventions.md 3.8, 4.4).
uniform vec3 eye;               // world-space eye position
uniform samplerCube env;
@@DECLS@@
in vec3 position;
in vec3 normal;
layout(location = 0) out vec4 frag_color;

@@OPTICS@@

// F * reflection + (1 - F) * refraction for one eta (n_incident / n_transmitted on this side).
// At TIR F = 1: the refraction (GLSL's zero vector there) gets no weight.
vec3 dielectric_color(vec3 I, vec3 N, float eta, vec3 reflection) {
    float F = fresnel_dielectric(I, N, eta);
    vec3 refraction = F < 1.0 ? texture(env, refract(I, N, eta)).rgb : vec3(0.0);
    return F * reflection + (1.0 - F) * refraction;
}

void main() {
    vec3 n = normalize(normal);
    vec3 eye_to_point = normalize(position - eye);
    // diffenv: a back face is a ray arriving from inside: the facing normal (and 1/eta).
    bool inside = !gl_FrontFacing;
    if (inside) n = -n;
    vec3 reflection = texture(env, reflect(eye_to_point, n)).rgb;
@@ETA_COLOR@@
    frag_color = vec4(color, 1.0);
}
