@@HEADER@@
// diffenv export: a full-screen triangle for the ray-casting fragment program
// (glDrawArrays(GL_TRIANGLES, 0, 3) with no attributes; desktop core GL needs a bound VAO).
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    gl_Position = vec4(2.0 * p - 1.0, 0.0, 1.0);
}
