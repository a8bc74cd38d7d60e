// diffenv.Plane (two-sided; the back side is 'inside').
const vec3 PLANE_POINT = @@POINT@@;
const vec3 PLANE_NORMAL = @@NORMAL@@;
const vec3 PLANE_U = @@U@@;
const vec3 PLANE_V = @@V@@;
const bool PLANE_BOUNDED = @@BOUNDED@@;  // false: an infinite plane
const float PLANE_EXTENT = @@EXTENT@@;   // half-width of the square along PLANE_U and PLANE_V (unused if unbounded)
bool hit_object(vec3 o, vec3 d, float t_min, out float t, out vec3 n) {
    float denom = dot(d, PLANE_NORMAL);
    t = denom != 0.0 ? dot(PLANE_POINT - o, PLANE_NORMAL) / denom : 0.0;
    n = PLANE_NORMAL;
    if (!(denom != 0.0 && t > t_min)) return false;
    vec3 rel = o + t * d - PLANE_POINT;
    if (PLANE_BOUNDED && (abs(dot(rel, PLANE_U)) > PLANE_EXTENT || abs(dot(rel, PLANE_V)) > PLANE_EXTENT)) return false;
    return true;
}
