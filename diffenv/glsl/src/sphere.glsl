// diffenv.Sphere: perpendicular-distance discriminant, cancellation-free roots.
const vec3 SPHERE_CENTER = @@CENTER@@;
const float SPHERE_RADIUS = @@RADIUS@@;
bool hit_object(vec3 o, vec3 d, float t_min, out float t, out vec3 n) {
    vec3 oc = o - SPHERE_CENTER;
    float b = dot(oc, d);
    vec3 perp = oc - b * d;
    float r2 = SPHERE_RADIUS * SPHERE_RADIUS;
    float disc = r2 - dot(perp, perp);
    t = 0.0;
    n = vec3(0.0, 0.0, 1.0);
    if (!(disc >= 0.0)) return false;
    float sq = sqrt(disc);
    float c = dot(oc, oc) - r2;
    float q = -b - (b >= 0.0 ? 1.0 : -1.0) * sq;
    float ta = q != 0.0 ? c / q : 0.0;
    float t0 = min(ta, q), t1 = max(ta, q);
    if (!(t1 > t_min)) return false;
    t = t0 > t_min ? t0 : t1;
    n = (o + t * d - SPHERE_CENTER) / SPHERE_RADIUS;
    return true;
}
