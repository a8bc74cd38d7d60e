// @@WHAT@@
bool hit_object(vec3 o, vec3 d, float t_min, out float t, out vec3 n) {
    t = 0.0;
    n = vec3(0.0, 0.0, 1.0);
    return false;
}
