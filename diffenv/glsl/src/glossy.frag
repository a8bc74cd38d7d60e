@@HEADER@@
// diffenv export: the lecture's glossy fragment program (@@DIALECT@@).
uniform vec3 eye;               // world-space eye position
uniform samplerCube env;
@@DECLS@@
in vec3 position;
in vec3 normal;
layout(location = 0) out vec4 frag_color;

@@OPTICS@@

@@PHONG@@

void main() {
    vec3 n = normalize(normal);
    vec3 eye_to_point = normalize(position - eye);
    // diffenv: a back face is a ray arriving from inside: the facing normal.
    bool inside = !gl_FrontFacing;
    if (inside) n = -n;
    vec3 reflected = reflect(eye_to_point, n);
    vec3 mirror = texture(env, reflected).rgb;
    vec3 lit = phong(position, n, -eye_to_point, ambient, diffuse, specular, shininess);
    frag_color = vec4(glossy_weight * mirror + (1.0 - glossy_weight) * lit, 1.0);
}
