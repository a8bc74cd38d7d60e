flat in vec3 v0, v1, v2, n0, n1, n2;
vec3 safe_normalize3(vec3 x) { float l = length(x); return l > 0.0 ? x / l : vec3(0.0); }
void main() {
    vec3 d = camera_ray();
    vec3 e1 = v1 - v0, e2 = v2 - v0;
    vec3 p = cross(d, e2);
    float det = dot(e1, p);
    float inv = det != 0.0 ? 1.0 / det : 0.0;
    vec3 s = cam_eye - v0;
    float u = dot(s, p) * inv;
    vec3 q = cross(s, e1);
    float v = dot(d, q) * inv;
    float t = dot(e2, q) * inv;
    vec3 geo = safe_normalize3(cross(e1, e2));
    vec3 n = safe_normalize3((1.0 - u - v) * n0 + u * n1 + v * n2);
    if (dot(n, geo) < 0.0) n = geo;  // keep the shading normal on the geometric side
    frag_color = vec4(shade(d, n, dot(d, geo) > 0.0, cam_eye + t * d), 1.0);
}
