// diffenv's fused CPU kernel: one ray's shading, written once for a scalar S (values with S = T,
// derivatives with S = Dual<T>), the texel-slope rules (st_gradient), and the sphere of two interfaces.

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>

#include "texture.h"

namespace {

// ---- Scalar helpers, written once for a scalar S -----------------------------------------------
// S = T computes values; S = Dual<T> carries d / d (eta_c, bias, scale, power) along (forward-mode
// dual numbers, with the reference's derivative conventions at its guards).

template <typename T>
struct Dual {
  T v;
  T d[4];
  Dual() = default;
  Dual(T x) : v(x), d{T(0), T(0), T(0), T(0)} {}  // NOLINT: a constant converts implicitly
  friend Dual operator+(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v + b.v;
    for (int i = 0; i < 4; ++i) r.d[i] = a.d[i] + b.d[i];
    return r;
  }
  friend Dual operator-(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v - b.v;
    for (int i = 0; i < 4; ++i) r.d[i] = a.d[i] - b.d[i];
    return r;
  }
  friend Dual operator-(const Dual& a) {
    Dual r;
    r.v = -a.v;
    for (int i = 0; i < 4; ++i) r.d[i] = -a.d[i];
    return r;
  }
  friend Dual operator*(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v * b.v;
    for (int i = 0; i < 4; ++i) r.d[i] = a.d[i] * b.v + a.v * b.d[i];
    return r;
  }
  friend Dual operator/(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v / b.v;
    for (int i = 0; i < 4; ++i) r.d[i] = (a.d[i] - r.v * b.d[i]) / b.v;
    return r;
  }
};

template <typename T>
__attribute__((always_inline)) inline T value(T x) {
  return x;
}
template <typename T>
__attribute__((always_inline)) inline T value(const Dual<T>& x) {
  return x.v;
}
template <typename T>
inline T seeded(T x, int) {
  return x;
}
template <typename T>
inline Dual<T> seeded(const Dual<T>& x, int slot) {
  Dual<T> r(x.v);
  r.d[slot] = T(1);
  return r;
}
// seeded(x, slot) where base >= 0 (the material's slots), x itself where base < 0 (no slot: the
// geometry's tangents fill them).
template <typename S>
inline S seed(const S& x, int base, int slot) {
  return base < 0 ? x : seeded(x, slot);
}

// sqrt for a positive argument (callers guard x > 0, as safe_sqrt's double where does).
template <typename T>
inline T sqrt_pos(T x) {
  return std::sqrt(x);
}
template <typename T>
inline Dual<T> sqrt_pos(const Dual<T>& x) {
  Dual<T> r(std::sqrt(x.v));
  for (int i = 0; i < 4; ++i) r.d[i] = x.d[i] * (T(0.5) / r.v);
  return r;
}

// x**p for x > 0 (diffenv.safemath.safe_pow's positive branch).
template <typename T>
__attribute__((always_inline)) inline T pow_pos(T x, T p) {
  // The builtins, not std::pow: called from the no-trapping-math section, std::pow's float
  // overload stays an out-of-line wrapper (reached through the PLT).
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>);
  if constexpr (std::is_same_v<T, float>)
    return __builtin_powf(x, p);
  else
    return __builtin_pow(x, p);
}
template <typename T>
inline Dual<T> pow_pos(const Dual<T>& x, const Dual<T>& p) {
  Dual<T> r(std::pow(x.v, p.v));
  const T dx = p.v * std::pow(x.v, p.v - T(1)), dp = r.v * std::log(x.v);
  // A zero tangent contributes nothing, as JAX's symbolic zeros (dx may overflow: 0 * inf).
  for (int i = 0; i < 4; ++i) r.d[i] = (x.d[i] != 0 ? x.d[i] * dx : T(0)) + (p.d[i] != 0 ? p.d[i] * dp : T(0));
  return r;
}

// jnp.minimum / jnp.maximum: at a tie the derivative is the mean of the two (lax.min's balanced rule).
template <typename S>
inline S min_s(const S& a, const S& b) {
  if (value(a) < value(b)) return a;
  if (value(b) < value(a)) return b;
  return (a + b) * S(0.5);
}
template <typename S>
inline S max_s(const S& a, const S& b) {
  if (value(a) > value(b)) return a;
  if (value(b) > value(a)) return b;
  return (a + b) * S(0.5);
}

template <typename S>
inline S dot3(const S* a, const S* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

template <typename S>
inline S safe_sqrt_s(const S& x) {
  return value(x) > 0 ? sqrt_pos(x) : S(0);
}

// diffenv.safemath.safe_div(1, x, fill=1).
template <typename S>
inline S inv_or_one(const S& x) {
  return value(x) != 0 ? S(1) / x : S(1);
}

template <typename S>
__attribute__((always_inline)) inline S safe_pow_s(const S& x, const S& p) {
  using T = decltype(value(x));
  return value(x) > 0 ? pow_pos(x, p) : S(value(p) == 0 ? T(1) : T(0));
}

// diffenv.safemath.safe_pow then diffenv.optics.fresnel_from_base: pow overflow gives w its limit
// (constant in scale), and the clamp has derivative 1 on [0, 1].
template <typename S>
__attribute__((always_inline)) inline S fresnel_from_pow(const S& pw, const S& bias, const S& scale) {
  using T = decltype(value(pw));
  const S w = __builtin_isfinite(value(pw)) ? bias + scale * pw : (value(scale) > 0 ? S(1) : (value(scale) < 0 ? S(0) : bias));
  return value(w) < T(0) ? S(0) : (value(w) > T(1) ? S(1) : w);
}
template <typename S>
inline S fresnel_s(const S& base, const S& bias, const S& scale, const S& power) {
  return fresnel_from_pow(safe_pow_s(base, power), bias, scale);  // pow once: where it overflows w takes its limit
}

// diffenv.optics.refract_xyz: T (zero at TIR) and whether the ray is in TIR.
template <typename S>
inline bool refract_s(const S* I, const S* N, const S& eta, const S& d, S* out) {
  const S k = S(1) - eta * eta * (S(1) - d * d);
  const bool tir = value(k) < 0;
  const S f = eta * d + safe_sqrt_s(k);
  for (int i = 0; i < 3; ++i) out[i] = tir ? S(0) : eta * I[i] - f * N[i];
  return tir;
}

// diffenv.inside.normalize_xyz.
template <typename S>
inline void normalize_s(S* v) {
  const S sq = dot3(v, v);
  const S inv = value(sq) > 0 ? S(1) / sqrt_pos(sq) : S(0);
  for (int i = 0; i < 3; ++i) v[i] = v[i] * inv;
}

// A ray's lookups, located but not yet read: the reflection (or background) tap and one
// refraction tap per channel (shade_ray, per ray; the colour path's tiles keep theirs as separate
// components in TileRays, locate them all, prefetch their texels and only then read them).
// Whether a ray's colour reads its reflection (or background) tap: always but for glass (kind 1),
// whose colour reads it only in a channel in TIR that shows the reflection (not black). The
// reflection of a sphere samples the whole map, so its texels are mostly cache misses, and
// reading them for nothing cost glass renders about a third of their time.
inline bool needs_a(uint8_t kind, uint8_t tir, bool tir_black) { return kind != 1 || (tir != 0 && !tir_black); }

template <typename T>
struct RayTaps {
  Tap<T> a;     // along the reflection (hits) or the ray (misses, skybox)
  Tap<T> t[3];  // along each channel's refraction
  T w;          // the Fresnel weight
  uint8_t kind; // 0: the colour is a; 1: refraction (glass); 2: Fresnel blend
  uint8_t tir;  // bit c: channel c is in total internal reflection
};

template <typename T>
inline void locate_ray(const Texture<T>& tex, const T* I, const T* n_out, bool hit, bool inside, const T* prm, int64_t model,
                       RayTaps<T>& rt) {
  rt.kind = 0;
  rt.tir = 0;
  rt.w = T(0);
  if (model == kSkybox) {
    rt.a = tex.locate(I[0], I[1], I[2]);
    return;
  }
  const T sgn = inside ? T(-1) : T(1);
  const T N[3] = {n_out[0] * sgn, n_out[1] * sgn, n_out[2] * sgn};
  const T d = N[0] * I[0] + N[1] * I[1] + N[2] * I[2];
  const T two_d = T(2) * d;
  T Ad[3];
  for (int i = 0; i < 3; ++i) Ad[i] = hit ? I[i] - two_d * N[i] : I[i];
  rt.a = tex.locate(Ad[0], Ad[1], Ad[2]);
  if (model == kMirror || !hit) return;
  rt.kind = model == kFresnel ? 2 : 1;
  if (model == kFresnel) rt.w = fresnel_s(T(1) + d, prm[3], prm[4], prm[5]);
  for (int c = 0; c < 3; ++c) {
    T e = prm[c];
    if (inside) e = e != 0 ? T(1) / e : T(1);
    const T k = T(1) - e * e * (T(1) - d * d);
    if (k < 0) {
      rt.tir |= uint8_t(1u << c);
    } else {
      const T f = e * d + (k > 0 ? std::sqrt(k) : T(0));
      rt.t[c] = tex.locate(e * I[0] - f * N[0], e * I[1] - f * N[1], e * I[2] - f * N[2]);
    }
  }
}

template <typename T>
inline void read_ray(const Texture<T>& tex, const RayTaps<T>& rt, bool tir_black, T* col) {
  T A[3] = {T(0), T(0), T(0)};
  if (needs_a(rt.kind, rt.tir, tir_black)) tex.read3(rt.a, A);
  if (rt.kind == 0) {
    for (int c = 0; c < 3; ++c) col[c] = A[c];
    return;
  }
  for (int c = 0; c < 3; ++c) {
    const T v = (rt.tir >> c & 1) ? (tir_black ? T(0) : A[c]) : tex.read(rt.t[c], c);
    col[c] = rt.kind == 2 ? rt.w * A[c] + (T(1) - rt.w) * v : v;
  }
}

// The colour of one ray in channels 0..2 (diffenv.shading.shade_channel).
template <typename T>
inline void shade_ray(const Texture<T>& tex, const T* I, const T* n_out, bool hit, bool inside, const T* prm, int64_t model,
                      bool tir_black, T* col) {
  RayTaps<T> rt;
  locate_ray(tex, I, n_out, hit, inside, prm, model, rt);
  read_ray(tex, rt, tir_black, col);
}

// d(s, t)/dr of diffenv.faces.face_st_xyz (the face held fixed), for a non-zero direction: with
// the reference's power-of-two rescaling r' = k r (constant in derivatives), d/dr = k d/dr'.
template <typename T>
inline void st_gradient(T rx, T ry, T rz, T* ds, T* dt) {
  const T m = std::max(std::max(std::fabs(rx), std::fabs(ry)), std::fabs(rz));
  T k = T(1);
  if (m < T(1e-18) && m > 0) {
    int e = 0;
    std::frexp(m, &e);
    const int lim = std::numeric_limits<T>::max_exponent - 2;
    k = std::ldexp(T(1), std::clamp(-e, -lim, lim));
  }
  const T r[3] = {rx * k, ry * k, rz * k};
  const T ax = std::fabs(r[0]), ay = std::fabs(r[1]), az = std::fabs(r[2]);
  const bool is_x = (ax >= ay) && (ax >= az);
  const bool is_y = !is_x && (ay >= az);
  // sc = cs * r[is], tc = ct * r[it], ma = |r[a]|; ds is non-zero at is and a, dt at it and a.
  // Kept in registers (a variable index put them in memory: each += waited on a store).
  // The faces: x (a 0, is 2, it 1), y (a 1, is 0, it 2), z (a 2, is 0, it 1).
  const T cs = is_x ? (r[0] >= 0 ? T(-1) : T(1)) : (is_y ? T(1) : (r[2] >= 0 ? T(1) : T(-1)));
  const T ct = is_y ? (r[1] >= 0 ? T(1) : T(-1)) : T(-1);
  const T ra = is_x ? r[0] : (is_y ? r[1] : r[2]);
  const T ris = is_x ? r[2] : r[0], rit = is_y ? r[2] : r[1];
  const T ma = std::fabs(ra);
  const T inv = T(1) / ma;
  const T sgn = ra >= 0 ? T(1) : T(-1);  // jnp.abs's derivative (1 at 0)
  const T dinv = -(inv * inv) * sgn;     // d(1/ma)/dr[a]
  const T sc = cs * ris, tc = ct * rit;
  // 0 + x as the sums into zeroed entries did (a -0 product becomes +0), then the factor 0.5 k.
  const T h = T(0.5) * k;
  const T s_is = (T(0) + cs * inv) * h, s_a = (T(0) + sc * dinv) * h;
  const T t_it = (T(0) + ct * inv) * h, t_a = (T(0) + tc * dinv) * h;
  const T zero = T(0) * h;
  if (is_x) {
    ds[0] = s_a, ds[1] = zero, ds[2] = s_is;
    dt[0] = t_a, dt[1] = t_it, dt[2] = zero;
  } else if (is_y) {
    ds[0] = s_is, ds[1] = s_a, ds[2] = zero;
    dt[0] = zero, dt[1] = t_a, dt[2] = t_it;
  } else {
    ds[0] = s_is, ds[1] = zero, ds[2] = s_a;
    dt[0] = zero, dt[1] = t_it, dt[2] = t_a;
  }
}

// One channel's lookup along r (tp: its tap, located along r) and its gradient g = d value / d r
// (zero for nearest and for the zero direction, as the reference's derivatives).
template <typename T>
inline T lookup_gradient(const Texture<T>& tex, const Tap<T>& tp, T rx, T ry, T rz, int64_t ch, T* g) {
  g[0] = g[1] = g[2] = T(0);
  if (tp.zero || !tex.bilinear) return tex.read(tp, ch);
  T q[4];  // the quad read once: the value as Texture::read computes it, and its slopes
  tex.quad(tp, ch, q);
  const T g00 = q[0], g01 = q[1], g10 = q[2], g11 = q[3];
  T top, bot;
  const T val = Texture<T>::blend(q, tp.au, tp.av, top, bot);
  const T Sf = T(tex.S);
  const T dval_ds = ((g01 - g00) * (T(1) - tp.av) + (g11 - g10) * tp.av) * tp.cu * Sf;
  const T dval_dt = (bot - top) * tp.cv * Sf;
  T ds[3], dt[3];
  st_gradient(rx, ry, rz, ds, dt);
  for (int j = 0; j < 3; ++j) g[j] = dval_ds * ds[j] + dval_dt * dt[j];
  return val;
}

// ---- Two interfaces (interfaces=2) on a sphere -------------------------------------------------
// The reference (diffenv.shading._two_interfaces, diffenv.inside.through_xyz and chain_xyz) written
// once for a scalar S (see the scalar helpers above).

// The geometry's tangents of one ray in the four dual slots (shade2_tan: the pose's, through the
// geometry pass): of its outward normal and of its hit point.
template <typename T>
struct GeoSeeds {
  T dn[4][3], dp[4][3];
};

// A vector's dual slots from one ray's tangents: x[i].d[k] = sign * dx[k][i] (values do nothing).
template <typename T>
inline void seed_vector(Dual<T>* x, const T (*dx)[3], T sign = T(1)) {
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 4; ++k) x[i].d[k] = dx[k][i] * sign;
}
template <typename T>
inline void seed_vector(T*, const T (*)[3], T = T(1)) {}

// U is T, or Dual<T> where the sphere's centre and radius carry tangents (the pose's: shade2_tan).
template <typename U>
struct Sphere {
  U c[3], r, t_min;  // t_min = rel_eps * radius, as the reference's inner_hit (compared, never differentiated)
};

// diffenv.geometry.Sphere.intersect_xyz from p along dir with t > t_min, and the inward normal
// (the normal facing a ray inside); false where missed. The sphere is of T, or of S = Dual<T>.
template <typename S, typename U>
inline bool sphere_inner_hit(const Sphere<U>& sp, const S* p, const S* dir, S* hpos, S* Nin) {
  using T = decltype(value(p[0]));
  S oc[3];
  for (int i = 0; i < 3; ++i) oc[i] = p[i] - S(sp.c[i]);
  const S b = dot3(oc, dir);
  S perp[3];
  for (int i = 0; i < 3; ++i) perp[i] = oc[i] - b * dir[i];
  const S r2 = S(sp.r * sp.r);
  const S disc = r2 - dot3(perp, perp);
  const S sq = safe_sqrt_s(disc);
  const S c = dot3(oc, oc) - r2;
  const S q = -b - S(value(b) >= 0 ? T(1) : T(-1)) * sq;
  const S ta = value(q) != 0 ? c / q : S(0);
  const S t0 = min_s(ta, q), t1 = max_s(ta, q);
  const T t_min = value(sp.t_min);
  const bool mask = value(disc) >= 0 && value(t1) > t_min;
  const S t = value(t0) > t_min ? t0 : t1;
  const S tt = mask ? t : S(0);
  for (int i = 0; i < 3; ++i) hpos[i] = p[i] + tt * dir[i];
  for (int i = 0; i < 3; ++i) Nin[i] = mask ? -((hpos[i] - S(sp.c[i])) / S(sp.r)) : S(i == 2 ? T(-1) : T(0));
  return mask;
}

template <typename T>
struct Two {
  bool on;  // two interfaces (false: one)
  Sphere<T> sphere;
  int64_t bounces;
  bool exit_fresnel;
  // shade2_tan: the sphere with the pose's tangents in its dual slots (null: the material's
  // derivatives, the Jacobian targets' slots eta_c, bias, scale, power).
  const Sphere<Dual<T>>* tangent_sphere = nullptr;
};

}  // namespace
