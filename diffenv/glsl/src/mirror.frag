@@HEADER@@
// diffenv export: the lecture's mirror fragment program (@@DIALECT@@).
uniform vec3 eye;               // world-space eye position
uniform samplerCube env;
in vec3 position;
in vec3 normal;
layout(location = 0) out vec4 frag_color;

@@OPTICS@@

void main() {
    vec3 n = normalize(normal);
    vec3 eye_to_point = normalize(position - eye);
    // diffenv: a back face is a ray arriving from inside: the facing normal.
    bool inside = !gl_FrontFacing;
    if (inside) n = -n;
    vec3 reflected = reflect(eye_to_point, n);
    frag_color = vec4(texture(env, reflected).rgb, 1.0);
}
