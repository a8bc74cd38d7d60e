// diffenv.Torus: the quartic in the ray parameter, split into monotone pieces at the roots of
// its derivative (those of the cubic found the same way), bisected, the first root kept, then
// one Newton step on the signed distance. float32: 28 bisection steps, as diffenv uses.
const vec3 TORUS_CENTER = @@CENTER@@;
const vec3 TORUS_AXIS = @@AXIS@@;
const vec3 TORUS_U = @@U@@;
const vec3 TORUS_V = @@V@@;
const float TORUS_MAJOR = @@MAJOR@@;
const float TORUS_MINOR = @@MINOR@@;
vec3 torus_local(vec3 x) { return vec3(dot(x, TORUS_U), dot(x, TORUS_V), dot(x, TORUS_AXIS)); }
float torus_sdf(vec3 p) {
    vec3 q = torus_local(p - TORUS_CENTER);
    float rho = sqrt(q.x * q.x + q.y * q.y);
    return sqrt((rho - TORUS_MAJOR) * (rho - TORUS_MAJOR) + q.z * q.z) - TORUS_MINOR;
}
vec3 safe_normalize(vec3 x) { float l = length(x); return l > 0.0 ? x / l : vec3(0.0); }
vec3 torus_normal(vec3 p) {
    vec3 rel = p - TORUS_CENTER;
    vec3 radial = safe_normalize(rel - dot(rel, TORUS_AXIS) * TORUS_AXIS);
    return safe_normalize(rel - TORUS_MAJOR * radial);
}
// Polynomial a0 t^4 + a.x t^3 + a.y t^2 + a.z t + a.w (quartic) or a0 t^3 + a.x t^2 + a.y t + a.z (cubic).
float poly(float a0, vec4 a, bool quartic, float t) {
    float v = ((a0 * t + a.x) * t + a.y) * t + a.z;
    return quartic ? v * t + a.w : v;
}
float bisect(float a0, vec4 a, bool quartic, float lo, float hi, out bool has) {
    float flo = poly(a0, a, quartic, lo), fhi = poly(a0, a, quartic, hi);
    has = (flo <= 0.0) != (fhi <= 0.0);
    bool rising = fhi > flo;
    for (int i = 0; i < 28; ++i) {
        float mid = 0.5 * (lo + hi);
        bool right = (poly(a0, a, quartic, mid) <= 0.0) == rising;
        if (right) lo = mid; else hi = mid;
    }
    return 0.5 * (lo + hi);
}
bool hit_object(vec3 o, vec3 d, float t_min, out float t, out vec3 n) {
    float L = TORUS_MAJOR + TORUS_MINOR;
    float R = TORUS_MAJOR / L, r = TORUS_MINOR / L;
    vec3 ol = torus_local(o - TORUS_CENTER) / L;
    vec3 dl = torus_local(d);
    float tmin = t_min / L;
    t = 0.0;
    n = vec3(0.0, 0.0, 1.0);
    float b = dot(ol, dl);
    vec3 perp = ol - b * dl;
    float disc = (1.0 + 1e-3) * (1.0 + 1e-3) - dot(perp, perp);
    float sq = sqrt(max(disc, 0.0));
    float ta = max(-b - sq, tmin), tb = -b + sq;
    if (!(disc > 0.0 && tb > ta)) return false;
    float span = tb - ta;
    vec3 p0 = ol + ta * dl;
    float m = dot(p0, p0), nn = dot(p0, dl);
    float k = m + R * R - r * r;
    float dxy = dl.x * dl.x + dl.y * dl.y;
    float pdxy = p0.x * dl.x + p0.y * dl.y;
    float pxy = p0.x * p0.x + p0.y * p0.y;
    vec4 c4 = vec4(4.0 * nn, 4.0 * nn * nn + 2.0 * k - 4.0 * R * R * dxy,
                   4.0 * nn * k - 8.0 * R * R * pdxy, k * k - 4.0 * R * R * pxy);
    vec4 c3 = vec4(3.0 * c4.x, 2.0 * c4.y, c4.z, 0.0);
    float qd = 36.0 * c4.x * c4.x - 96.0 * c4.y;
    float qs = sqrt(max(qd, 0.0));
    float q1 = clamp((-6.0 * c4.x - qs) / 24.0, 0.0, span);
    float q2 = clamp((-6.0 * c4.x + qs) / 24.0, 0.0, span);
    float cb[4] = float[4](0.0, q1, q2, span);
    float qb[5];
    qb[0] = 0.0;
    qb[4] = span;
    for (int i = 0; i < 3; ++i) {
        bool has;
        float root = bisect(4.0, c3, false, cb[i], cb[i + 1], has);
        qb[i + 1] = has ? root : cb[i + 1];
    }
    bool found = false;
    float th = 0.0;
    for (int i = 0; i < 4; ++i) {
        bool has;
        float root = bisect(1.0, c4, true, qb[i], qb[i + 1], has);
        if (has && !found) { th = root; found = true; }
    }
    if (!found) return false;
    float t0 = (th + ta) * L;
    vec3 p = o + t0 * d;
    float dFdt = dot(torus_normal(p), d);
    t = t0 - (dFdt != 0.0 ? torus_sdf(p) / dFdt : 0.0);
    n = torus_normal(o + t * d);
    return true;
}
