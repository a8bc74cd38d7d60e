@@HEADER@@
// diffenv export: the lecture's vertex program. Everything is shaded in world space, so the
// program gets the model matrix alone (the view matrix goes into view_projection).
uniform mat4 model_matrix;     // object -> world
uniform mat3 normal_matrix;    // transpose(inverse(mat3(model_matrix)))
uniform mat4 view_projection;  // world -> clip: projection * view (gluLookAt)
layout(location = 0) in vec3 vertex_position;
layout(location = 1) in vec3 vertex_normal;
out vec3 position;             // world-space position of the fragment
out vec3 normal;               // world-space normal of the fragment
void main() {
    vec4 p = model_matrix * vec4(vertex_position, 1.0);
    position = p.xyz;
    normal = normal_matrix * vertex_normal;
    gl_Position = view_projection * p;
}
