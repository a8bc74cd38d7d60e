#version 300 es
precision highp float;
uniform mat4 view_projection;
layout(location = 0) in vec3 vertex_position;
layout(location = 1) in vec3 corner0;
layout(location = 2) in vec3 corner1;
layout(location = 3) in vec3 corner2;
layout(location = 4) in vec3 corner_normal0;
layout(location = 5) in vec3 corner_normal1;
layout(location = 6) in vec3 corner_normal2;
flat out vec3 v0, v1, v2, n0, n1, n2;
void main() {
    v0 = corner0; v1 = corner1; v2 = corner2;
    n0 = corner_normal0; n1 = corner_normal1; n2 = corner_normal2;
    gl_Position = view_projection * vec4(vertex_position, 1.0);
}
