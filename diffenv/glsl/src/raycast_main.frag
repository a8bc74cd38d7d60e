void main() {
    vec3 d = camera_ray();
    float t;
    vec3 n;
    vec3 color;
    if (show_object && model != 0 && hit_object(cam_eye, d, 0.0, t, n)) {
        color = shade(d, n, dot(d, n) > 0.0, cam_eye + t * d);
    } else {
        color = texture(env, d).rgb;  // misses show the environment
    }
    frag_color = vec4(color, 1.0);
}
