// diffenv's fused CPU shading kernel (an XLA FFI custom call; docs/conventions.md).
//
// One pass over the pixels computes what diffenv.shading.shade_channel computes for the
// renderer's fast path (one interface; Skybox, Mirror, Glass, Fresnel or dispersion; nearest or
// bilinear lookups in a padded texture), averaged over the camera's samples. Every operation is
// the reference's, in the same order and precision, so the two agree to rounding. Both let the
// compiler contract a*b + c into fused multiply-adds (XLA does on CPUs with FMA; this library is
// built with -ffp-contract=fast for the building CPU), not always the same ones: in float32 a
// direction can differ by an ulp (docs/conventions.md §6.2). The Jacobian targets also return d colour / d params, the
// derivatives the reference's automatic differentiation gives (diffenv.kernel uses them when only
// the material parameters carry tangents, as in the fits; other tangents take the reference's JVP).
//
// Inputs (n = spp * P rays, P pixels):
//   dirs (spp, P, 3), normal (spp, P, 3) outward unit normals, mask (spp, P) and inside (spp, P)
//   booleans, table (N, C) the padded texel-major texture, or the six faces unpadded with border
//   their one-texel borders (see Texture; border is (0, C) for a padded table), params (6,) = eta (3, one per channel),
//   bias, scale, power; view (0,) when the rays are given, or eye (3), basis (9) and for a sphere
//   its centre and radius (4): the kernel then computes the rays and first hits itself (spp 1,
//   dirs, normal, mask and inside empty; see Rays). Outputs (P, 3), and for the Jacobian targets
//   (P, 3, 6) as well.
// Attributes: model (0 skybox, 1 mirror, 2 glass, 3 fresnel, 4 dielectric), filter (0 nearest,
//   1 bilinear), tir (0 reflect, 1 black), size (the face size S), spp, width (W: pixels are (H, W)
//   row-major), height, th and aspect (the camera's tan(fov_y / 2) and W / H, read with a view). The two-interface targets (diffenv_shade2*, diffenv_normal2*) take two more inputs,
//   position (spp, P, 3) and sphere (4,), and attributes bounces, exit and eps (see make_two).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

enum Model : int64_t { kSkybox = 0, kMirror = 1, kGlass = 2, kFresnel = 3, kDielectric = 4 };

template <typename T>
struct Tap {
  // The top-left texel: its flat index in the table, or with edge (a tap that reads the border of
  // an unpadded table, Texture::texel per texel) its index (face * P + r) * P + c in the padded
  // (P = S + 2)^2 faces. Kept small: a tile holds 4 taps for each of its 256 rays.
  int64_t base;
  T au, av;      // bilinear weights (unused for nearest)
  T cu, cv;      // derivatives of the clamped weights in u, v: 1 inside (0, 1), 1/2 at 0 or 1 (jnp.clip's ties)
  bool edge;
  bool zero;     // a zero direction samples to 0
};

template <typename T>
inline T clip_slope(T x) {
  return (x > 0 && x < 1) ? T(1) : ((x == 0 || x == 1) ? T(0.5) : T(0));
}

// diffenv.faces.face_st_xyz then the filter's index arithmetic (diffenv.sampling).
template <typename T>
inline Tap<T> locate(T rx, T ry, T rz, int64_t S, bool bilinear, int64_t& face_out, int64_t& r_out, int64_t& c_out) {
  Tap<T> tap{0, T(0), T(0), T(0), T(0), false, !(rx != 0 || ry != 0 || rz != 0)};
  // Rescale by a power of two near 1/max|r_i| (exact), as the reference does, so that 1/ma of a
  // tiny direction stays finite.
  // Only tiny directions need it: scaling by a power of two changes no value otherwise.
  const T m = std::max(std::max(std::fabs(rx), std::fabs(ry)), std::fabs(rz));
  if (m < T(1e-18) && m > 0) {
    int e = 0;
    std::frexp(m, &e);
    const int lim = std::numeric_limits<T>::max_exponent - 2;
    const T k = std::ldexp(T(1), std::clamp(-e, -lim, lim));
    rx *= k;
    ry *= k;
    rz *= k;
  }
  const T ax = std::fabs(rx), ay = std::fabs(ry), az = std::fabs(rz);
  const bool is_x = (ax >= ay) && (ax >= az);
  const bool is_y = !is_x && (ay >= az);
  int64_t face;
  T sc, tc, ma;
  if (is_x) {
    face = rx >= 0 ? 0 : 1;
    sc = rx >= 0 ? -rz : rz;
    tc = -ry;
    ma = std::fabs(rx);
  } else if (is_y) {
    face = ry >= 0 ? 2 : 3;
    sc = rx;
    tc = ry >= 0 ? rz : -rz;
    ma = std::fabs(ry);
  } else {
    face = rz >= 0 ? 4 : 5;
    sc = rz >= 0 ? rx : -rx;
    tc = -ry;
    ma = std::fabs(rz);
  }
  const T inv = ma > 0 ? T(1) / ma : T(0);
  const T s = (sc * inv + T(1)) * T(0.5);
  const T t = (tc * inv + T(1)) * T(0.5);
  const int64_t P = S + 2;
  const T Sf = T(S);
  // Clamp and convert; a NaN (never expected) reads texel 0 instead of out of bounds.
  auto to_index = [](T x, T lo, T hi) -> int64_t {
    x = x < lo ? lo : (x > hi ? hi : x);
    return x == x ? static_cast<int64_t>(x) : 0;
  };
  int64_t r, c;
  if (bilinear) {
    const T u = s * Sf - T(0.5);
    const T v = t * Sf - T(0.5);
    T fu0 = std::floor(u), fv0 = std::floor(v);
    fu0 = std::min(std::max(fu0, T(-1)), Sf - T(1));
    fv0 = std::min(std::max(fv0, T(-1)), Sf - T(1));
    T au = u - fu0, av = v - fv0;
    tap.cu = clip_slope(au);
    tap.cv = clip_slope(av);
    tap.au = std::min(std::max(au, T(0)), T(1));
    tap.av = std::min(std::max(av, T(0)), T(1));
    c = to_index(fu0, T(-1), Sf - T(1)) + 1;
    r = to_index(fv0, T(-1), Sf - T(1)) + 1;
  } else {
    c = to_index(std::floor(s * Sf), T(0), Sf - T(1)) + 1;
    r = to_index(std::floor(t * Sf), T(0), Sf - T(1)) + 1;
  }
  tap.base = (face * P + r) * P + c;
  face_out = face, r_out = r, c_out = c;
  return tap;
}

// The cube map in one of two layouts. Padded: table holds six padded (S + 2)^2 faces (a
// diffenv.sampling.Texture) and border is null. Unpadded: table holds the six S^2 faces as they
// are and border their one-texel borders (diffenv.sampling.border_texels: per face the top row,
// the left and right texel of each row, the bottom row), so that no padded copy is made per call.
// Texels are addressed by the padded face's (face, row, column) either way.
template <typename T>
struct Texture {
  const T* table;
  const T* border;  // null: table is padded
  int64_t nc;       // channels per texel
  int64_t S;
  bool bilinear;

  // A texel of an unpadded table by its padded-face coordinates (only edge taps, which exist
  // only with a border, read this way). Indices are in range by construction: face in [0, 6), row
  // and column in [0, S + 2) (the caller checks the sizes of table and border).
  inline T texel(int64_t f, int64_t r, int64_t c, int64_t ch) const {
    const int64_t P = S + 2;
    if (r >= 1 && r <= S && c >= 1 && c <= S) return table[((f * S + r - 1) * S + c - 1) * nc + ch];
    const int64_t b = r == 0 ? c : (r == P - 1 ? P + 2 * S + c : P + 2 * (r - 1) + (c == 0 ? 0 : 1));
    return border[(f * (4 * S + 4) + b) * nc + ch];
  }

  // diffenv.faces.face_st_xyz then the filter's index arithmetic, for this layout.
  inline Tap<T> locate(T x, T y, T z) const {
    int64_t f, r, c;
    Tap<T> tp = ::locate(x, y, z, S, bilinear, f, r, c);
    if (border != nullptr) {
      const int64_t hi = bilinear ? S - 1 : S;  // a 2 x 2 block inside the face, or one texel
      tp.edge = r < 1 || r > hi || c < 1 || c > hi;
      if (!tp.edge) tp.base = (f * S + r - 1) * S + c - 1;  // else it stays the padded index
    }
    return tp;
  }

  // The table's row stride (texels) of a tap that is not an edge tap.
  inline int64_t row() const { return border == nullptr ? S + 2 : S; }

  // The texel at offset (dr, dc) from an edge tap's top-left texel. Out of line (and the edge
  // quad below): edge taps are rare, and inlining them kept read() from being inlined (the
  // padded path took 40% longer).
  __attribute__((noinline)) T edge_texel(const Tap<T>& tp, int64_t dr, int64_t dc, int64_t ch) const {
    const int64_t P = S + 2;
    return texel(tp.base / (P * P), tp.base / P % P + dr, tp.base % P + dc, ch);
  }

  // The four texels of a bilinear tap: top-left, top-right, bottom-left, bottom-right.
  __attribute__((noinline)) void edge_quad(const Tap<T>& tp, int64_t ch, T* g) const {
    g[0] = edge_texel(tp, 0, 0, ch);
    g[1] = edge_texel(tp, 0, 1, ch);
    g[2] = edge_texel(tp, 1, 0, ch);
    g[3] = edge_texel(tp, 1, 1, ch);
  }

  __attribute__((always_inline)) inline void quad(const Tap<T>& tp, int64_t ch, T* g) const {
    if (__builtin_expect(!tp.edge, 1)) {
      const T* p = table + tp.base * nc + ch;
      const int64_t w = row();
      g[0] = p[0];
      g[1] = p[nc];
      g[2] = p[w * nc];
      g[3] = p[(w + 1) * nc];
      return;
    }
    edge_quad(tp, ch, g);
  }

  // The bilinear blend of a quad g (top-left, top-right, bottom-left, bottom-right) at weights
  // (au, av), with its two rows' blends in top and bot (read, read3 and lookup_gradient all blend
  // here, so their values agree bit for bit).
  __attribute__((always_inline)) static inline T blend(const T* g, T au, T av, T& top, T& bot) {
    top = g[0] * (T(1) - au) + g[1] * au;
    bot = g[2] * (T(1) - au) + g[3] * au;
    return top * (T(1) - av) + bot * av;
  }

  __attribute__((always_inline)) inline T read(const Tap<T>& tp, int64_t ch) const {
    if (tp.zero) return T(0);
    if (!bilinear) return tp.edge ? edge_texel(tp, 0, 0, ch) : table[tp.base * nc + ch];
    T g[4], top, bot;
    quad(tp, ch, g);
    return blend(g, tp.au, tp.av, top, bot);
  }

  // read(tp, c) for the channels c = 0, 1, 2 at once (the same operations per channel; the tap's
  // checks and address once).
  __attribute__((always_inline)) inline void read3(const Tap<T>& tp, T* out) const {
    if (tp.zero || !bilinear || tp.edge) {
      for (int c = 0; c < 3; ++c) out[c] = read(tp, c);
      return;
    }
    const T* p = table + tp.base * nc;
    const int64_t w = row() * nc;
    for (int c = 0; c < 3; ++c) {
      const T g[4] = {p[c], p[nc + c], p[w + c], p[w + nc + c]};
      T top, bot;
      out[c] = blend(g, tp.au, tp.av, top, bot);
    }
  }

  inline T lookup(T x, T y, T z, int64_t ch) const { return read(locate(x, y, z), ch); }
};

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

template <typename T>
struct Sphere {
  T c[3], r, t_min;  // t_min = rel_eps * radius, as the reference's inner_hit
};

// diffenv.geometry.Sphere.intersect_xyz from p along dir with t > t_min, and the inward normal
// (the normal facing a ray inside); false where missed.
template <typename S, typename T>
inline bool sphere_inner_hit(const Sphere<T>& sp, const S* p, const S* dir, S* hpos, S* Nin) {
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
  const bool mask = value(disc) >= 0 && value(t1) > sp.t_min;
  const S t = value(t0) > sp.t_min ? t0 : t1;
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
};

// The unit directions of m <= 16 camera rays of one image row, columns c0 .. c0 + m - 1, at height
// y (diffenv.Camera.rays at pixel centres; th = tan(fov_y / 2), aspect = width / height). Outside the
// no-trapping-math section below: there, GCC 12 leaves this loop scalar.
template <typename T>
__attribute__((noinline)) void camera_dirs(const T* basis, T y, T th, T aspect, int64_t W, int32_t c0, int32_t m, T* __restrict d0s,
                                           T* __restrict d1s, T* __restrict d2s) {
  const T b0 = basis[0], b1 = basis[1], b2 = basis[2], u0 = basis[3], u1 = basis[4], u2 = basis[5];
  const T w0 = basis[6], w1 = basis[7], w2 = basis[8];
  for (int32_t i = 0; i < m; ++i) {  // image sizes are far below 2^31 (diffenv.limits)
    const T x = (T(2) * (T(c0 + i) + T(0.5)) / T(W) - T(1)) * th * aspect;
    const T d0 = x * b0 + y * u0 - w0, d1 = x * b1 + y * u1 - w1, d2 = x * b2 + y * u2 - w2;
    const T len = std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
    d0s[i] = d0 / len, d1s[i] = d1 / len, d2s[i] = d2 / len;
  }
}

// The loops below select between values computed on both sides; -fno-trapping-math lets GCC keep
// them so (with trapping math it moves a guarded division back under its condition, and the loop
// stays scalar). Values are unchanged: no operation is reassociated or contracted differently, and
// nothing here reads the floating-point exception flags. Only this section, from the rays to the
// tile's reads (globally, the option slowed the scalar shading; the camera's sphere hits in
// Rays::row stayed scalar without it).
#pragma GCC push_options
#pragma GCC optimize("no-trapping-math")

// fabs, floor and sqrt as builtins: the std:: functions, compiled outside this section, would not
// be inlined into it.
template <typename T>
inline T abs_b(T x) {
  if constexpr (std::is_same_v<T, float>) return __builtin_fabsf(x); else return __builtin_fabs(x);
}
template <typename T>
inline T floor_b(T x) {
  if constexpr (std::is_same_v<T, float>) return __builtin_floorf(x); else return __builtin_floor(x);
}
template <typename T>
inline T sqrt_b(T x) {
  if constexpr (std::is_same_v<T, float>) return __builtin_sqrtf(x); else return __builtin_sqrt(x);
}

// ---- The rays the shading reads ----------------------------------------------------------------
// Given per ray (diffenv.geometry_pass's directions and hits), or computed here per pixel at
// spp = 1 from the camera (diffenv.Camera.rays at pixel centres) and, where the scene has one, a
// sphere's first hits (diffenv.geometry.Sphere.intersect_xyz and Hits.build, t > 0), with the
// reference's operations in its order, so that render(scene, params) needs no geometry pass.

template <typename T>
struct Ray {
  T d[3], n[3], pos[3];  // unit direction, outward normal ((0, 0, 1) where missed), first hit
  bool hit, inside;
};

// Up to 16 rays of one image row, as separate components (a loop over them vectorizes); pos only
// where computed from a camera.
template <typename T>
struct RowRays {
  T d[3][16], n[3][16], pos[3][16];
  bool hit[16], inside[16];
};

template <typename T>
struct Rays {
  const T *I, *N, *pos;  // given: (n, 3) each; pos may be null (one interface)
  const bool *hit, *ins;
  bool camera;           // computed from eye, basis (and sphere) instead
  bool object;           // the camera sees a sphere (else every ray misses)
  T eye[3], basis[9], th, aspect;
  Sphere<T> sphere;      // t_min 0
  int64_t W, H;

  inline void get(int64_t k, Ray<T>& ry) const {
    if (!camera) {
      for (int i = 0; i < 3; ++i) ry.d[i] = I[3 * k + i], ry.n[i] = N[3 * k + i], ry.pos[i] = pos == nullptr ? T(0) : pos[3 * k + i];
      ry.hit = hit[k];
      ry.inside = ins[k];
      return;
    }
    RowRays<T> one;
    row(k, 1, one);
    for (int i = 0; i < 3; ++i) ry.d[i] = one.d[i][0], ry.n[i] = one.n[i][0], ry.pos[i] = one.pos[i][0];
    ry.hit = one.hit[0];
    ry.inside = one.inside[0];
  }

  // Rays k0 .. k0 + m - 1 (m <= 16, one image row at spp = 1, or any rays given); given rays
  // without their hit points (the one-interface colours do not read them). From a camera: the
  // reference's operations in its order, written without branches so that the loops vectorize.
  inline void row(int64_t k0, int64_t m, RowRays<T>& o) const {
    if (!camera) {
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = k0 + i;
        for (int j = 0; j < 3; ++j) o.d[j][i] = I[3 * k + j], o.n[j][i] = N[3 * k + j];
        o.hit[i] = hit[k];
        o.inside[i] = ins[k];
      }
      return;
    }
    const int64_t rw = k0 / W, c0 = k0 - rw * W;
    const T y = (T(1) - T(2) * (T(rw) + T(0.5)) / T(H)) * th;
    const T cx = sphere.c[0], cy = sphere.c[1], cz = sphere.c[2], rad = sphere.r;
    const T ox = eye[0] - cx, oy = eye[1] - cy, oz = eye[2] - cz;
    const T r2 = rad * rad, cc = (ox * ox + oy * oy + oz * oz) - r2;
    T* d0s = o.d[0];
    T* d1s = o.d[1];
    T* d2s = o.d[2];
    camera_dirs(basis, y, th, aspect, W, int32_t(c0), int32_t(m), d0s, d1s, d2s);  // c0, m < 2^31 (diffenv.limits)
    if (!object) {  // every ray misses: Hits.build's neutral values
      for (int64_t i = 0; i < m; ++i) {
        o.n[0][i] = T(0), o.n[1][i] = T(0), o.n[2][i] = T(1), o.hit[i] = o.inside[i] = false;
        for (int j = 0; j < 3; ++j) o.pos[j][i] = eye[j] + T(0) * o.d[j][i];
      }
      return;
    }
    T* n0s = o.n[0];
    T* n1s = o.n[1];
    T* n2s = o.n[2];
    for (int64_t i = 0; i < m; ++i) {
      const T d0 = d0s[i], d1 = d1s[i], d2 = d2s[i];
      const T b = ox * d0 + oy * d1 + oz * d2;
      const T p0 = ox - b * d0, p1 = oy - b * d1, p2 = oz - b * d2;
      const T disc = r2 - (p0 * p0 + p1 * p1 + p2 * p2);
      const T sq = sqrt_b(disc > T(0) ? disc : T(0));  // safe_sqrt: 0 where disc <= 0
      const T q = -b - (b >= T(0) ? T(1) : T(-1)) * sq;
      const T ta = q != T(0) ? cc / (q != T(0) ? q : T(1)) : T(0);
      const T t0 = ta < q ? ta : (q < ta ? q : (ta + q) * T(0.5));  // min_s, max_s
      const T t1 = ta > q ? ta : (q > ta ? q : (ta + q) * T(0.5));
      const bool h = (disc >= T(0)) & (t1 > T(0));
      const T tt = h ? (t0 > T(0) ? t0 : t1) : T(0);
      const T q0 = eye[0] + tt * d0, q1 = eye[1] + tt * d1, q2 = eye[2] + tt * d2;  // the hit (the eye where missed)
      o.pos[0][i] = q0, o.pos[1][i] = q1, o.pos[2][i] = q2;
      const T n0 = (q0 - cx) / rad, n1 = (q1 - cy) / rad, n2 = (q2 - cz) / rad;
      n0s[i] = h ? n0 : T(0);
      n1s[i] = h ? n1 : T(0);
      n2s[i] = h ? n2 : T(1);
      o.hit[i] = h;
      o.inside[i] = h & ((d0 * n0s[i] + d1 * n1s[i] + d2 * n2s[i]) > T(0));
    }
  }
};

// ---- The colour path over a tile, as separate components -----------------------------------------
// The operations of locate_ray, Texture::locate and read_ray in their order, written
// as loops over the up to 16 rays of a tile row without branches, so that the compiler vectorizes
// them (called per ray, the locates were a third of a render). The tile is 16 x 16 rays.

constexpr int kTileSide = 16;  // a tile is kTileSide x kTileSide rays
constexpr int kTileRays = kTileSide * kTileSide;
static_assert(kTileSide <= 16, "a tile row fits one RowRays");

// Located taps of a tile (Tap as separate components; the flags as 0 or 1 in T, a width the loops
// below vectorize).
template <typename T>
struct TileTaps {
  int32_t base[kTileRays];  // < 6 (S + 2)^2 < 2^31 (diffenv.limits.FACE_SIZE_MAX)
  T au[kTileRays], av[kTileRays], cu[kTileRays], cv[kTileRays], edge[kTileRays], zero[kTileRays];

  __attribute__((always_inline)) inline Tap<T> tap(int i) const { return Tap<T>{base[i], au[i], av[i], cu[i], cv[i], edge[i] != T(0), zero[i] != T(0)}; }
  inline void set(int i, const Tap<T>& tp) {
    base[i] = int32_t(tp.base), au[i] = tp.au, av[i] = tp.av, cu[i] = tp.cu, cv[i] = tp.cv, edge[i] = T(tp.edge), zero[i] = T(tp.zero);
  }
};

// A tile's rays, located: the reflection (or background) taps a, one refraction tap per channel t,
// the Fresnel weights w, and per ray its kind and TIR bits (as RayTaps).
template <typename T>
struct TileRays {
  TileTaps<T> a, t[3];
  T w[kTileRays], pw[kTileRays];  // pw: safe_pow(1 + d, power) of a Fresnel hit (the Jacobians read it)
  uint8_t kind[kTileRays], tir[kTileRays];
};

// Texture::locate of the directions (x, y, z)[i], i < m <= 16, into slots off + i of o, for a
// face size S >= 2. Written for GCC 12's vectorizer: restrict pointers, selects between values
// computed unconditionally, std::max and std::min by value (their references kept the loop
// scalar), flags of the lanes' width, and index checks as one unsigned comparison.
template <bool kBilinear, bool kUnpadded, bool kSlopes, typename T>
inline void locate_row(const Texture<T>& tex, const T* __restrict x, const T* __restrict y, const T* __restrict z, int m, TileTaps<T>& o,
                       int off) {
  const int32_t S = int32_t(tex.S), P = S + 2;
  const T Sf = T(tex.S);
  const uint32_t lim = uint32_t((kBilinear ? S - 1 : S) - 1);  // r, c in [1, hi]: the block is inside the face
  int32_t* __restrict base = o.base + off;
  T* __restrict aus = o.au + off;
  T* __restrict avs = o.av + off;
  T* __restrict cus = o.cu + off;
  T* __restrict cvs = o.cv + off;
  T* __restrict edges = o.edge + off;
  T* __restrict zeros = o.zero + off;
  auto vmax = [](T a, T b) { return a < b ? b : a; };  // std::max
  auto vmin = [](T a, T b) { return b < a ? b : a; };  // std::min
  int tiny = 0;
  for (int i = 0; i < m; ++i) {
    const T rx = x[i], ry = y[i], rz = z[i], nx = -rx, ny = -ry, nz = -rz;
    const T ax = abs_b(rx), ay = abs_b(ry), az = abs_b(rz);
    const T mm = vmax(vmax(ax, ay), az);
    tiny |= (mm < T(1e-18)) & (mm > T(0));  // rescaled below, per ray, as ::locate does
    const T zsum = ax + ay + az;             // 0 exactly for a zero direction (NaN is not zero)
    zeros[i] = zsum == T(0) ? T(1) : T(0);
    const bool is_x = (ax >= ay) & (ax >= az);
    const bool is_y = !is_x & (ay >= az);
    const bool is_z = !is_x & !is_y;
    const bool px = rx >= T(0), py = ry >= T(0), pz = rz >= T(0);
    const int32_t face = 2 * (int32_t(!is_x) + int32_t(is_z)) + int32_t((is_x & !px) | (is_y & !py) | (is_z & !pz));
    const T sx = px ? nz : rz, sz = pz ? rx : nx;
    const T syz = is_y ? rx : sz;
    const T sc = is_x ? sx : syz;
    const T ty = py ? rz : nz;
    const T tc = is_y ? ty : ny;
    const T myz = is_y ? ay : az;
    const T ma = is_x ? ax : myz;
    const T q = T(1) / (ma > T(0) ? ma : T(1));
    const T inv = ma > T(0) ? q : T(0);
    const T s = (sc * inv + T(1)) * T(0.5);
    const T t = (tc * inv + T(1)) * T(0.5);
    T cu, cv;  // ::locate's to_index arguments, clamped (a NaN stays NaN and reads texel 0)
    if (kBilinear) {
      const T u = s * Sf - T(0.5);
      const T v = t * Sf - T(0.5);
      const T fu0 = vmin(vmax(floor_b(u), T(-1)), Sf - T(1));
      const T fv0 = vmin(vmax(floor_b(v), T(-1)), Sf - T(1));
      const T au = u - fu0, av = v - fv0;
      aus[i] = vmin(vmax(au, T(0)), T(1));
      avs[i] = vmin(vmax(av, T(0)), T(1));
      if (kSlopes) {  // clip_slope: 1 inside (0, 1), 1/2 at 0 or 1 (exclusive cases: the sum is exact)
        cus[i] = ((au > T(0)) & (au < T(1)) ? T(1) : T(0)) + ((au == T(0)) | (au == T(1)) ? T(0.5) : T(0));
        cvs[i] = ((av > T(0)) & (av < T(1)) ? T(1) : T(0)) + ((av == T(0)) | (av == T(1)) ? T(0.5) : T(0));
      } else {  // the colours do not read them
        cus[i] = cvs[i] = T(0);
      }
      cu = fu0, cv = fv0;  // already in [-1, S - 1]
    } else {
      cu = vmin(vmax(floor_b(s * Sf), T(0)), Sf - T(1));
      cv = vmin(vmax(floor_b(t * Sf), T(0)), Sf - T(1));
      aus[i] = avs[i] = cus[i] = cvs[i] = T(0);
    }
    const int32_t c = int32_t(cu == cu ? cu : T(0)) + 1;
    const int32_t r = int32_t(cv == cv ? cv : T(0)) + 1;
    const int32_t padded = (face * P + r) * P + c;
    if (kUnpadded) {
      const int32_t edge = int32_t(uint32_t(r - 1) > lim) | int32_t(uint32_t(c - 1) > lim);
      const int32_t inner = (face * S + r - 1) * S + c - 1;
      edges[i] = T(edge);
      base[i] = edge ? padded : inner;
    } else {
      edges[i] = T(0);
      base[i] = padded;
    }
  }
  if (tiny)  // a tiny, non-zero direction (never from unit rays): ::locate's exact rescaling
    for (int i = 0; i < m; ++i) {
      const T mm = std::max(std::max(abs_b(x[i]), abs_b(y[i])), abs_b(z[i]));
      if (mm < T(1e-18) && mm > T(0)) o.set(off + i, tex.locate(x[i], y[i], z[i]));
    }
}

// locate_row for any face size; the clamp slopes cu, cv (the Jacobians') where slopes, else 0.
template <typename T>
inline void locate_dirs(const Texture<T>& tex, const T* x, const T* y, const T* z, int m, bool slopes, TileTaps<T>& o, int off) {
  const bool unpadded = tex.border != nullptr;
  if (tex.S < 2) {  // every bilinear tap of a 1 x 1 face reads the border: per ray
    for (int i = 0; i < m; ++i) o.set(off + i, tex.locate(x[i], y[i], z[i]));
  } else if (tex.bilinear) {
    if (unpadded)
      slopes ? locate_row<true, true, true>(tex, x, y, z, m, o, off) : locate_row<true, true, false>(tex, x, y, z, m, o, off);
    else
      slopes ? locate_row<true, false, true>(tex, x, y, z, m, o, off) : locate_row<true, false, false>(tex, x, y, z, m, o, off);
  } else if (unpadded) {
    locate_row<false, true, false>(tex, x, y, z, m, o, off);
  } else {
    locate_row<false, false, false>(tex, x, y, z, m, o, off);
  }
}

// locate_ray for the m <= 16 rays of one tile row rr, into slots off + i of o (the flags as T
// for the vectorizer, as in locate_row).
template <typename T>
inline void locate_rays(const Texture<T>& tex, const RowRays<T>& rr, int m, const T* prm, int64_t model, bool slopes, TileRays<T>& o,
                        int off) {
  for (int i = 0; i < m; ++i) o.kind[off + i] = 0, o.tir[off + i] = 0, o.w[off + i] = T(0);
  if (model == kSkybox) {
    locate_dirs(tex, rr.d[0], rr.d[1], rr.d[2], m, slopes, o.a, off);
    return;
  }
  T hit[16], ins[16];
  for (int i = 0; i < m; ++i) hit[i] = rr.hit[i] ? T(1) : T(0), ins[i] = rr.inside[i] ? T(1) : T(0);
  T N[3][16], D[16], A[3][16];
  for (int i = 0; i < m; ++i) {
    const T sgn = ins[i] != T(0) ? T(-1) : T(1);
    const T n0 = rr.n[0][i] * sgn, n1 = rr.n[1][i] * sgn, n2 = rr.n[2][i] * sgn;
    const T I0 = rr.d[0][i], I1 = rr.d[1][i], I2 = rr.d[2][i];
    const T d = n0 * I0 + n1 * I1 + n2 * I2;
    const T two_d = T(2) * d;
    const T R0 = I0 - two_d * n0, R1 = I1 - two_d * n1, R2 = I2 - two_d * n2;
    const bool h = hit[i] != T(0);
    A[0][i] = h ? R0 : I0;
    A[1][i] = h ? R1 : I1;
    A[2][i] = h ? R2 : I2;
    N[0][i] = n0, N[1][i] = n1, N[2][i] = n2, D[i] = d;
  }
  locate_dirs(tex, A[0], A[1], A[2], m, slopes, o.a, off);
  bool any = false;  // a row that misses the object reads no refraction (kind 0): none located
  for (int i = 0; i < m; ++i) any |= rr.hit[i];
  if (model == kMirror || !any) return;
  for (int c = 0; c < 3; ++c) {
    const T e_out = prm[c], e_in = e_out != 0 ? T(1) / e_out : T(1);
    T Tr[3][16], tir[16];
    for (int i = 0; i < m; ++i) {
      const T e = ins[i] != T(0) ? e_in : e_out, d = D[i];
      const T k = T(1) - e * e * (T(1) - d * d);
      tir[i] = k < T(0) ? T(1) : T(0);
      const T f = e * d + sqrt_b(k > T(0) ? k : T(0));  // sqrt(0) = 0 where k <= 0 (unused at TIR)
      Tr[0][i] = e * rr.d[0][i] - f * N[0][i];
      Tr[1][i] = e * rr.d[1][i] - f * N[1][i];
      Tr[2][i] = e * rr.d[2][i] - f * N[2][i];
    }
    for (int i = 0; i < m; ++i) o.tir[off + i] |= uint8_t((tir[i] != T(0) ? 1u : 0u) << c);
    locate_dirs(tex, Tr[0], Tr[1], Tr[2], m, slopes, o.t[c], off);
  }
  const uint8_t kind = model == kFresnel ? 2 : 1;
  for (int i = 0; i < m; ++i) {
    const bool h = rr.hit[i];
    o.kind[off + i] = h ? kind : 0;
    o.tir[off + i] = h ? o.tir[off + i] : 0;
  }
  if (model == kFresnel)  // pow does not vectorize: once per hit
    for (int i = 0; i < m; ++i)
      if (rr.hit[i]) {
        const T pw = safe_pow_s(T(1) + D[i], prm[5]);
        o.pw[off + i] = pw;
        o.w[off + i] = fresnel_from_pow(pw, prm[3], prm[4]);
      }
}

template <typename T>
inline void prefetch_taps(const Texture<T>& tex, const TileTaps<T>& tt, int i) {
  if (tt.zero[i] != T(0) || tt.edge[i] != T(0)) return;  // a border tap (rare) is not prefetched
  const T* row = tex.table + int64_t(tt.base[i]) * tex.nc;
  __builtin_prefetch(row);
  if (tex.bilinear) {
    const int64_t next = tex.row() * tex.nc;
    __builtin_prefetch(row + 2 * tex.nc - 1);  // a tap's two texels may straddle two cache lines
    __builtin_prefetch(row + next);
    __builtin_prefetch(row + next + 2 * tex.nc - 1);
  }
}

// The prefetches of tile slot i's texels (a border tap, rare, is not prefetched).
template <typename T>
inline void prefetch_tile_ray(const Texture<T>& tex, const TileRays<T>& o, int i, bool tir_black) {
  if (needs_a(o.kind[i], o.tir[i], tir_black)) prefetch_taps(tex, o.a, i);
  if (o.kind[i] == 0) return;
  for (int c = 0; c < 3; ++c)
    if (!(o.tir[i] >> c & 1)) prefetch_taps(tex, o.t[c], i);
}

// The colour of tile slot i (read_ray's, from the tile's taps) given its reflection (or background)
// value A (read_reflections': zeros where not needs_a).
template <typename T>
inline void finish_tile_ray(const Texture<T>& tex, const TileRays<T>& o, int i, bool tir_black, const T* A, T* col) {
  if (o.kind[i] == 0) {
    for (int c = 0; c < 3; ++c) col[c] = A[c];
    return;
  }
  const T w = o.w[i];
  for (int c = 0; c < 3; ++c) {
    const T v = (o.tir[i] >> c & 1) ? (tir_black ? T(0) : A[c]) : tex.read(o.t[c].tap(i), c);
    col[c] = o.kind[i] == 2 ? w * A[c] + (T(1) - w) * v : v;
  }
}

// The reflection (or background) values of a tile's m slots into A, zeros where the colour does
// not use them (needs_a), in a loop of their own. Those taps are mostly cache misses (a sphere's
// reflection samples the whole map). Read one ray at a time, between the ray's other work, few of
// them were in flight at once, and prefetching them did not help; this loop is short, so the
// processor keeps many in flight (the README render took 20% less time on one core, a third less on
// two). The colours (read_tile) and the Jacobians (tile_jacobians) read them so.
template <typename T>
inline void read_reflections(const Texture<T>& tex, const TileRays<T>& o, int m, bool tir_black, T (*A)[3]) {
  for (int i = 0; i < m; ++i) {
    A[i][0] = A[i][1] = A[i][2] = T(0);
    if (needs_a(o.kind[i], o.tir[i], tir_black)) tex.read3(o.a.tap(i), A[i]);
  }
}

// The colours of a tile's m slots into col (A: read_reflections' values).
template <typename T>
inline void read_tile(const Texture<T>& tex, const TileRays<T>& o, int m, bool tir_black, T (*A)[3], T (*col)[3]) {
  read_reflections(tex, o, m, tir_black, A);
  for (int i = 0; i < m; ++i) finish_tile_ray(tex, o, i, tir_black, A[i], col[i]);
}

// The colours and their Jacobian d col[c] / d prm[j] (prm = eta_0..2, bias, scale, power) of the
// m <= 16 rays of tile row rr (slots off + i of o, located by locate_rays with slopes; A:
// read_reflections' values), in loops the compiler vectorizes: the reads (the texel quads, their
// value and slopes along s and t) and the Fresnel weight ray by ray, then per channel the
// refraction's derivative along eta (its direction's, d(s, t)/dr's, and the value's), as separate
// components and without branches.
// The derivatives are the reference's, with its conventions (docs/conventions.md §6.3: the clamp's
// derivative 1 on [0, 1], safe_pow's zero power derivative at base 0, zero at TIR, where pow
// overflows, and for a lookup without slopes: nearest, a zero direction). The TIR decisions are the
// tile's, as the colours take them (k is computed here with the same operations as in
// locate_rays). A tiny refracted direction (never from unit rays) takes st_gradient's exact
// rescaling, ray by ray. Into out: per channel c the colour, d colour / d eta_c and
// d colour / d (bias, scale, power) (the other etas' entries are 0).
template <typename T>
struct RowJacobians {
  T col[3][16], eta[3][16], f[3][3][16];
};

template <typename T>
inline void jacobian_row(const Texture<T>& tex, const RowRays<T>& rr, int m, const T* prm, bool black, const TileRays<T>& o, int off,
                         const T (*A)[3], RowJacobians<T>& out) {
  bool any = false;  // a row without a refracting hit (misses, a skybox, a mirror): colours A, derivatives 0
  for (int i = 0; i < m; ++i) any |= o.kind[off + i] != 0;
  if (!any) {
    for (int i = 0; i < m; ++i)
      for (int c = 0; c < 3; ++c) {
        out.col[c][i] = A[off + i][c];
        out.eta[c][i] = out.f[c][0][i] = out.f[c][1][i] = out.f[c][2][i] = T(0);
      }
    return;
  }
  T N[3][16], D[16], ins[16], Ac[3][16];
  for (int i = 0; i < m; ++i) {
    ins[i] = rr.inside[i] ? T(1) : T(0);
    for (int c = 0; c < 3; ++c) Ac[c][i] = A[off + i][c];
  }
  for (int i = 0; i < m; ++i) {
    const T sgn = ins[i] != T(0) ? T(-1) : T(1);
    N[0][i] = rr.n[0][i] * sgn, N[1][i] = rr.n[1][i] * sgn, N[2][i] = rr.n[2][i] * sgn;
    D[i] = N[0][i] * rr.d[0][i] + N[1][i] * rr.d[1][i] + N[2][i] * rr.d[2][i];
  }
  // Ray by ray: each channel's value V and slopes DS, DT (d value / d s, d t; 0 where the value has
  // none: nearest, a zero direction, TIR), and the Fresnel weight W and its derivatives DW.
  T V[3][16], DS[3][16], DT[3][16], W[16], DW[3][16], kind[16], use[3][16], tirc[3][16];
  const T Sf = T(tex.S);
  for (int i = 0; i < m; ++i) {
    const int slot = off + i;
    const uint8_t kd = o.kind[slot], tb = o.tir[slot];
    kind[i] = T(kd);
    W[i] = DW[0][i] = DW[1][i] = DW[2][i] = T(0);
    for (int c = 0; c < 3; ++c) {
      V[c][i] = DS[c][i] = DT[c][i] = T(0);
      tirc[c][i] = (tb >> c & 1) ? T(1) : T(0);
      use[c][i] = T(0);
      if (kd == 0 || (tb >> c & 1)) continue;
      const Tap<T> tp = o.t[c].tap(slot);
      if (tp.zero || !tex.bilinear) {
        V[c][i] = tex.read(tp, c);
        continue;
      }
      T q[4], top, bot;
      tex.quad(tp, c, q);
      V[c][i] = Texture<T>::blend(q, tp.au, tp.av, top, bot);
      DS[c][i] = ((q[1] - q[0]) * (T(1) - tp.av) + (q[3] - q[2]) * tp.av) * tp.cu * Sf;
      DT[c][i] = (bot - top) * tp.cv * Sf;
      use[c][i] = T(1);
    }
    if (kd == 2) {
      const T bias = prm[3], scale = prm[4], base = T(1) + D[i], pw = o.pw[slot];
      T w, dw0, dw1 = T(0), dw2 = T(0);
      if (!__builtin_isfinite(pw)) {
        w = scale > 0 ? T(1) : (scale < 0 ? T(0) : bias);
        dw0 = scale == 0 ? T(1) : T(0);
      } else {
        w = bias + scale * pw;
        dw0 = T(1);
        dw1 = pw;
        if (base > 0) {
          if constexpr (std::is_same_v<T, float>) dw2 = scale * (pw * __builtin_logf(base));
          else dw2 = scale * (pw * __builtin_log(base));
        }
      }
      if (w < 0 || w > 1) {
        w = w < 0 ? T(0) : T(1);
        dw0 = dw1 = dw2 = T(0);
      }
      W[i] = w, DW[0][i] = dw0, DW[1][i] = dw1, DW[2][i] = dw2;
    }
  }
  for (int c = 0; c < 3; ++c) {
    const T eta = prm[c];
    const T e_in = eta != 0 ? T(1) / eta : T(1), de_in = eta != 0 ? -(T(1) / (eta * eta)) : T(0);
    T DV[16], tiny[16], Rd[3][16], Xd[3][16];  // r and d r / d eta per ray, for the tiny ones
    for (int i = 0; i < m; ++i) {
      const bool in = ins[i] != T(0);
      const T e = in ? e_in : eta, de = in ? de_in : T(1), d = D[i];
      const T k = T(1) - e * e * (T(1) - d * d);
      const bool kp = k > T(0);
      const T sq = kp ? sqrt_b(kp ? k : T(0)) : T(0);
      const T f = e * d + sq;
      const T dk = -(T(2) * e) * (T(1) - d * d) * de;
      const T dsq = kp ? dk / (kp ? T(2) * sq : T(1)) : T(0);
      const T df = d * de + dsq;
      const T I0 = rr.d[0][i], I1 = rr.d[1][i], I2 = rr.d[2][i];
      const T n0 = N[0][i], n1 = N[1][i], n2 = N[2][i];
      const T r0 = e * I0 - f * n0, r1 = e * I1 - f * n1, r2 = e * I2 - f * n2;
      const T x0 = de * I0 - df * n0, x1 = de * I1 - df * n1, x2 = de * I2 - df * n2;
      Rd[0][i] = r0, Rd[1][i] = r1, Rd[2][i] = r2, Xd[0][i] = x0, Xd[1][i] = x1, Xd[2][i] = x2;
      // st_gradient(r) at k = 1 (tiny directions are redone below).
      const T ax = abs_b(r0), ay = abs_b(r1), az = abs_b(r2);
      const T mm = ax < ay ? (ay < az ? az : ay) : (ax < az ? az : ax);
      tiny[i] = (mm < T(1e-18)) & (mm > T(0)) ? T(1) : T(0);
      const bool is_x = (ax >= ay) & (ax >= az);
      const bool is_y = !is_x & (ay >= az);
      const T cs = is_x ? (r0 >= T(0) ? T(-1) : T(1)) : (is_y ? T(1) : (r2 >= T(0) ? T(1) : T(-1)));
      const T ct = is_y ? (r1 >= T(0) ? T(1) : T(-1)) : T(-1);
      const T ra = is_x ? r0 : (is_y ? r1 : r2);
      const T ris = is_x ? r2 : r0, rit = is_y ? r2 : r1;
      const T ma = abs_b(ra);
      const T inv = T(1) / (ma > T(0) ? ma : T(1));  // ma = 0 (or NaN) only for a zero (or NaN) direction
      const T sgn = ra >= T(0) ? T(1) : T(-1);
      const T dinv = -(inv * inv) * sgn;
      const T sc = cs * ris, tc = ct * rit;
      const T h = T(0.5);  // 0.5 k at k = 1
      const T s_is = (T(0) + cs * inv) * h, s_a = (T(0) + sc * dinv) * h;
      const T t_it = (T(0) + ct * inv) * h, t_a = (T(0) + tc * dinv) * h;
      const T z0 = T(0) * h;
      const T ds0 = is_x ? s_a : s_is, ds1 = is_x ? z0 : (is_y ? s_a : z0), ds2 = is_x ? s_is : (is_y ? z0 : s_a);
      const T dt0 = is_x ? t_a : z0, dt1 = is_x ? t_it : (is_y ? t_a : t_it), dt2 = is_x ? z0 : (is_y ? t_it : t_a);
      const T a = DS[c][i], b = DT[c][i];
      const T g0 = a * ds0 + b * dt0, g1 = a * ds1 + b * dt1, g2 = a * ds2 + b * dt2;
      T dv = T(0);
      dv += g0 * x0;
      dv += g1 * x1;
      dv += g2 * x2;
      DV[i] = use[c][i] != T(0) ? dv : T(0);
    }
    for (int i = 0; i < m; ++i)
      if (tiny[i] != T(0) && use[c][i] != T(0)) {  // st_gradient's rescaling
        T ds[3], dt[3], dv = T(0);
        st_gradient(Rd[0][i], Rd[1][i], Rd[2][i], ds, dt);
        for (int j = 0; j < 3; ++j) dv += (DS[c][i] * ds[j] + DT[c][i] * dt[j]) * Xd[j][i];
        DV[i] = dv;
      }
    for (int i = 0; i < m; ++i) {
      const T a = Ac[c][i];
      const T v = tirc[c][i] != T(0) ? (black ? T(0) : a) : V[c][i];
      const T dv = DV[i], w = W[i];
      const bool fres = kind[i] == T(2), hitk = kind[i] != T(0);
      out.col[c][i] = hitk ? (fres ? w * a + (T(1) - w) * v : v) : a;
      out.eta[c][i] = hitk ? (fres ? (T(1) - w) * dv : dv) : T(0);
      for (int q = 0; q < 3; ++q) out.f[c][q][i] = fres ? DW[q][i] * (a - v) : T(0);
    }
  }
}

// through_s's first step for m <= 16 rays from p along the unit cur (inv_eta: 1 / eta of the exit),
// as separate components and without branches: the sphere's inner hit (sphere_inner_hit), the exit
// refraction (refract_s) and its normalization (normalize_s), with their operations in their order.
// Per ray: state 0 lost (out = cur), 1 leaves (out the exit direction, d its cosine for the
// Fresnel weight), 2 reflects internally (the caller traces it again, ray by ray).
template <typename T>
inline void exit_first_step(const Sphere<T>& sp, int m, const T (*p)[16], const T (*cur)[16], T inv_eta, T (*out)[16], T* dexit,
                            T* state) {
  const T r2 = sp.r * sp.r, ie = inv_eta;
  for (int i = 0; i < m; ++i) {
    const T c0 = cur[0][i], c1 = cur[1][i], c2 = cur[2][i];
    const T o0 = p[0][i] - sp.c[0], o1 = p[1][i] - sp.c[1], o2 = p[2][i] - sp.c[2];
    const T b = o0 * c0 + o1 * c1 + o2 * c2;
    const T q0 = o0 - b * c0, q1 = o1 - b * c1, q2 = o2 - b * c2;
    const T disc = r2 - (q0 * q0 + q1 * q1 + q2 * q2);
    const T sq = disc > T(0) ? sqrt_b(disc > T(0) ? disc : T(0)) : T(0);
    const T cc = (o0 * o0 + o1 * o1 + o2 * o2) - r2;
    const T q = -b - (b >= T(0) ? T(1) : T(-1)) * sq;
    const T ta = q != T(0) ? cc / (q != T(0) ? q : T(1)) : T(0);
    const T t0 = ta < q ? ta : (q < ta ? q : (ta + q) * T(0.5));
    const T t1 = ta > q ? ta : (q > ta ? q : (ta + q) * T(0.5));
    const bool mask = (disc >= T(0)) & (t1 > sp.t_min);
    const T t = t0 > sp.t_min ? t0 : t1;
    const T tt = mask ? t : T(0);
    const T h0 = p[0][i] + tt * c0, h1 = p[1][i] + tt * c1, h2 = p[2][i] + tt * c2;
    const T n0 = mask ? -((h0 - sp.c[0]) / sp.r) : T(0), n1 = mask ? -((h1 - sp.c[1]) / sp.r) : T(0);
    const T n2 = mask ? -((h2 - sp.c[2]) / sp.r) : T(-1);
    const T d = n0 * c0 + n1 * c1 + n2 * c2;
    const T k = T(1) - ie * ie * (T(1) - d * d);
    const bool tir = k < T(0);
    const T f = ie * d + (k > T(0) ? sqrt_b(k > T(0) ? k : T(0)) : T(0));
    const T e0 = tir ? T(0) : ie * c0 - f * n0, e1 = tir ? T(0) : ie * c1 - f * n1, e2 = tir ? T(0) : ie * c2 - f * n2;
    const T s2 = e0 * e0 + e1 * e1 + e2 * e2;
    const T inv = s2 > T(0) ? T(1) / sqrt_b(s2 > T(0) ? s2 : T(1)) : T(0);
    const bool leaves = mask & !tir;
    out[0][i] = leaves ? e0 * inv : c0;
    out[1][i] = leaves ? e1 * inv : c1;
    out[2][i] = leaves ? e2 * inv : c2;
    dexit[i] = d;
    state[i] = !mask ? T(0) : (tir ? T(2) : T(1));
  }
}

#pragma GCC pop_options

// Sample s of the tile of rows r0 <= row < r1 and columns c0 <= col < c0 + tw (at most kTileSide
// each): its rays (rr, one RowRays per row), their taps located (locate_rays) into slot
// i = (row - r0) * tw + (col - c0) of taps (with the clamp slopes where slopes: the Jacobians'),
// and the texels that the colours read prefetched (needs_a).
template <typename T>
inline void locate_tile(const Texture<T>& tex, const Rays<T>& rays, const T* prm, int64_t model, bool black, bool slopes, int64_t s, int64_t P,
                        int64_t width, int64_t r0, int64_t r1, int64_t c0, int64_t tw, TileRays<T>& taps, RowRays<T>* rr) {
  for (int64_t row = r0, i = 0; row < r1; ++row, i += tw) {
    rays.row(s * P + row * width + c0, tw, rr[row - r0]);
    locate_rays(tex, rr[row - r0], int(tw), prm, model, slopes, taps, int(i));
  }
  for (int i = 0, m = int((r1 - r0) * tw); i < m; ++i) prefetch_tile_ray(tex, taps, i, black);
}

// pixel_mean with Jacobians for a tile (locate_tile's; one interface, not the dielectric): per
// sample, each ray's colour and Jacobian computed from the tile's taps a tile row at a time
// (jacobian_row), summed over the samples in pixel_mean's order and
// divided by their count, into slot i of col (3 per slot) and jac (18 per slot).
template <typename T>
inline void tile_jacobians(const Texture<T>& tex, const Rays<T>& rays, const T* prm, int64_t model, bool black, int64_t P, int64_t width,
                           int64_t spp, int64_t r0, int64_t r1, int64_t c0, int64_t tw, TileRays<T>& taps, T* col, T* jac) {
  const int m = int((r1 - r0) * tw);
  for (int64_t s = 0; s < spp; ++s) {
    RowRays<T> rr[kTileSide];
    T A[kTileRays][3];
    locate_tile(tex, rays, prm, model, black, true, s, P, width, r0, r1, c0, tw, taps, rr);
    read_reflections(tex, taps, m, black, A);
    for (int row = 0, i0 = 0; row < int(r1 - r0); ++row, i0 += int(tw)) {
      RowJacobians<T> o;
      jacobian_row(tex, rr[row], int(tw), prm, black, taps, i0, A, o);
      for (int i = 0; i < int(tw); ++i)
        for (int c = 0; c < 3; ++c) {
          T* cp = col + 3 * (i0 + i) + c;
          T* jp = jac + 18 * (i0 + i) + 6 * c;
          const T jc[6] = {c == 0 ? o.eta[c][i] : T(0), c == 1 ? o.eta[c][i] : T(0), c == 2 ? o.eta[c][i] : T(0),
                           o.f[c][0][i], o.f[c][1][i], o.f[c][2][i]};
          *cp = s == 0 ? o.col[c][i] : *cp + o.col[c][i];
          for (int k = 0; k < 6; ++k) jp[k] = s == 0 ? jc[k] : jp[k] + jc[k];
        }
    }
  }
  if (spp == 1) return;  // x / 1 == x
  const T count = T(spp);
  for (int i = 0; i < 3 * m; ++i) col[i] /= count;
  for (int i = 0; i < 18 * m; ++i) jac[i] /= count;
}

// diffenv.inside.through_xyz for one ray entering at p along the unit dir: the exit direction
// (out) and weight. A ray stops at its exit or when it finds no surface (lost); one still inside
// after `bounces` internal reflections leaves along its last direction (weight 0 with tir black).
template <typename S, typename T>
inline S through_s(const Two<T>& two, const S* p0, const S* dir, const S& inv_eta, const S* fres, bool black, S* out) {
  S weight(T(1)), p[3], cur[3];
  for (int i = 0; i < 3; ++i) out[i] = p[i] = p0[i], cur[i] = dir[i];
  bool done = false;
  for (int64_t step = 0; step <= two.bounces && !done; ++step) {
    S hpos[3], N[3], T2[3];
    const bool mask = sphere_inner_hit(two.sphere, p, cur, hpos, N);
    const S d = dot3(N, cur);
    const bool tir = refract_s(cur, N, inv_eta, d, T2);
    if (!mask) {  // lost: leaves unbent
      for (int i = 0; i < 3; ++i) out[i] = cur[i];
      done = true;
    } else if (!tir) {  // leaves
      if (fres != nullptr) weight = weight * (S(1) - fresnel_s(S(1) + d, fres[0], fres[1], fres[2]));
      normalize_s(T2);
      for (int i = 0; i < 3; ++i) out[i] = T2[i];
      done = true;
    } else {  // reflects internally and goes on from the hit
      const S two_d = S(2) * d;
      for (int i = 0; i < 3; ++i) p[i] = hpos[i], cur[i] = cur[i] - two_d * N[i];
    }
  }
  if (!done) {  // trapped
    for (int i = 0; i < 3; ++i) out[i] = cur[i];
    if (black) weight = S(0);
  }
  return weight;
}

// One channel's lookup along a direction of S (its derivative through lookup_gradient).
template <typename T>
inline T lookup_s(const Texture<T>& tex, const T* r, int64_t ch) {
  return tex.lookup(r[0], r[1], r[2], ch);
}
template <typename T>
inline Dual<T> lookup_s(const Texture<T>& tex, const Dual<T>* r, int64_t ch) {
  T g[3];
  Dual<T> out(lookup_gradient(tex, tex.locate(r[0].v, r[1].v, r[2].v), r[0].v, r[1].v, r[2].v, ch, g));
  for (int i = 0; i < 4; ++i) out.d[i] = g[0] * r[0].d[i] + g[1] * r[1].d[i] + g[2] * r[2].d[i];
  return out;
}

// What every refracting model starts from at a hit: the facing normal N, d = dot(N, I), the
// reflection R and its located tap (the reflection carries no tangent), with I, N, R, d as S.
template <typename S, typename T>
struct Entry {
  Tap<T> ta;
  S I[3], N[3], R[3], d;
  Entry(const Texture<T>& tex, const T* I_, const T* n_out, bool inside) {
    const T sgn = inside ? T(-1) : T(1);
    const T Nt[3] = {n_out[0] * sgn, n_out[1] * sgn, n_out[2] * sgn};
    const T dt = Nt[0] * I_[0] + Nt[1] * I_[1] + Nt[2] * I_[2];
    const T two_d = T(2) * dt;
    const T Rt[3] = {I_[0] - two_d * Nt[0], I_[1] - two_d * Nt[1], I_[2] - two_d * Nt[2]};
    ta = tex.locate(Rt[0], Rt[1], Rt[2]);
    for (int i = 0; i < 3; ++i) I[i] = S(I_[i]), N[i] = S(Nt[i]), R[i] = S(Rt[i]);
    d = S(dt);
  }
};

// The colour of one hit ray with two interfaces in channels 0..2 (glass or Fresnel), and with
// S = Dual<T> its Jacobian jac[c][j] = d col[c] / d prm[j] (prm = eta_0..2, bias, scale, power).
template <typename S, typename T>
inline void shade_ray2(const Texture<T>& tex, const T* I_, const T* n_out, const T* pos, bool inside, const T* prm, int64_t model,
                       bool black, const Two<T>& two, T* col, T (*jac)[6]) {
  const Entry<S, T> en(tex, I_, n_out, inside);
  const S *I = en.I, *N = en.N, &d = en.d;
  const S P[3] = {S(pos[0]), S(pos[1]), S(pos[2])};
  const S fres[3] = {seeded(S(prm[3]), 1), seeded(S(prm[4]), 2), seeded(S(prm[5]), 3)};
  const bool fresnel = model == kFresnel;
  const S w = fresnel ? fresnel_s(S(T(1) + value(d)), fres[0], fres[1], fres[2]) : S(0);
  T A3[3];  // the reflection's colour: read3 for the Fresnel blend; glass reads it only at TIR
  if (fresnel) tex.read3(en.ta, A3);
  for (int c = 0; c < 3; ++c) {
    const S eta = seeded(S(prm[c]), 0);
    const S e = inside ? inv_or_one(eta) : eta;
    S Tdir[3];
    S v;
    const bool tir = refract_s(I, N, e, d, Tdir);
    const T A = fresnel ? A3[c] : (tir && !black ? tex.read(en.ta, c) : T(0));
    if (tir) {
      v = S(black ? T(0) : A);
    } else if (inside) {  // arrived from inside: it has just left, along the refraction
      v = lookup_s(tex, Tdir, c);
    } else {
      normalize_s(Tdir);
      S out[3];
      const S weight = through_s(two, P, Tdir, inv_or_one(e), two.exit_fresnel && fresnel ? fres : nullptr, black, out);
      v = lookup_s(tex, out, c) * weight;
    }
    if (fresnel) v = w * S(A) + (S(1) - w) * v;
    col[c] = value(v);
    if constexpr (!std::is_same_v<S, T>) {
      for (int j = 0; j < 6; ++j) jac[c][j] = T(0);
      jac[c][c] = v.d[0];
      for (int j = 0; j < 3; ++j) jac[c][3 + j] = v.d[1 + j];
    }
  }
}

// shade_ray2's colours (S = T) for the m <= 16 rays of one image row rr from a camera (misses
// included: the background along the ray) into col: first each hit ray's trace ray by ray (the
// refraction, and from outside the exit through the sphere, with its weight), then the
// reflections' and the exits' taps located in the vectorized loops of the one-interface tiles
// (locate_dirs) and their texels prefetched, and only then read (ray by ray, each lookup waited
// for its texels). Values are shade_ray2's: the same operations, and the tiles' locate is
// Texture::locate's.
template <typename T>
inline void two_row_colours(const Texture<T>& tex, const RowRays<T>& rr, int m, const T* prm, int64_t model, bool black, const Two<T>& two,
                            TileRays<T>& o, T (*col)[3]) {
  const bool fresnel = model == kFresnel;
  T R[3][16], X[3][3][16], wt[3][16], W[16];
  uint8_t mode[3][16];  // per channel: 0 the reflection (TIR), 1 a lookup along X times wt (2: to trace)
  for (int i = 0; i < m; ++i) {
    const T I_[3] = {rr.d[0][i], rr.d[1][i], rr.d[2][i]};
    W[i] = T(0);
    for (int c = 0; c < 3; ++c) {
      mode[c][i] = 0, wt[c][i] = T(0);
      for (int j = 0; j < 3; ++j) X[c][j][i] = I_[j];  // located, never read, where mode is 0
    }
    if (!rr.hit[i]) {  // the background along the ray
      for (int j = 0; j < 3; ++j) R[j][i] = I_[j];
      continue;
    }
    const bool inside = rr.inside[i];
    const T sgn = inside ? T(-1) : T(1);
    const T N[3] = {rr.n[0][i] * sgn, rr.n[1][i] * sgn, rr.n[2][i] * sgn};
    const T d = N[0] * I_[0] + N[1] * I_[1] + N[2] * I_[2];
    const T two_d = T(2) * d;
    for (int j = 0; j < 3; ++j) R[j][i] = I_[j] - two_d * N[j];
    if (fresnel) W[i] = fresnel_s(T(T(1) + d), prm[3], prm[4], prm[5]);
    for (int c = 0; c < 3; ++c) {
      const T e = inside ? inv_or_one(prm[c]) : prm[c];
      T Tdir[3];
      if (refract_s(I_, N, e, d, Tdir)) continue;  // TIR: the reflection
      mode[c][i] = 1;
      if (inside) {  // arrived from inside: it has just left, along the refraction
        for (int j = 0; j < 3; ++j) X[c][j][i] = Tdir[j];
        wt[c][i] = T(1);
      } else {  // the trace to the exit, below
        normalize_s(Tdir);
        mode[c][i] = 2;
        for (int j = 0; j < 3; ++j) X[c][j][i] = Tdir[j];
      }
    }
  }
  // The traces to the exit: their first step for the row at once, and ray by ray those that
  // reflect internally (bounces >= 0: make_two refuses others).
  T Pr[3][16];
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < m; ++i) Pr[j][i] = rr.pos[j][i];
  const T fres[3] = {prm[3], prm[4], prm[5]};
  for (int c = 0; c < 3; ++c) {
    bool any = false;
    for (int i = 0; i < m; ++i) any |= mode[c][i] == 2;
    if (!any) continue;
    const T ie = inv_or_one(prm[c]);  // from outside e = eta: the exit's 1 / e
    T out[3][16], dx[16], st[16];
    exit_first_step(two.sphere, m, Pr, X[c], ie, out, dx, st);
    for (int i = 0; i < m; ++i) {
      if (mode[c][i] != 2) continue;
      mode[c][i] = 1;
      if (st[i] == T(2)) {
        const T P[3] = {Pr[0][i], Pr[1][i], Pr[2][i]}, dir[3] = {X[c][0][i], X[c][1][i], X[c][2][i]};
        T o3[3];
        wt[c][i] = through_s(two, P, dir, ie, two.exit_fresnel && fresnel ? fres : nullptr, black, o3);
        for (int j = 0; j < 3; ++j) X[c][j][i] = o3[j];
        continue;
      }
      // through_s's weight 1, times 1 - F where it leaves with the exit's Fresnel weight
      wt[c][i] = st[i] == T(1) && two.exit_fresnel && fresnel ? T(1) - fresnel_s(T(T(1) + dx[i]), fres[0], fres[1], fres[2]) : T(1);
      for (int j = 0; j < 3; ++j) X[c][j][i] = out[j][i];
    }
  }
  locate_dirs(tex, R[0], R[1], R[2], m, false, o.a, 0);
  for (int c = 0; c < 3; ++c) locate_dirs(tex, X[c][0], X[c][1], X[c][2], m, false, o.t[c], 0);
  // The reflection (or background) is read where the colour uses it (as needs_a): a miss, the
  // Fresnel blend, or glass in a channel in TIR that shows the reflection.
  bool reads_a[16];
  for (int i = 0; i < m; ++i) {
    reads_a[i] = !rr.hit[i] || fresnel || (!black && (mode[0][i] == 0 || mode[1][i] == 0 || mode[2][i] == 0));
    if (reads_a[i]) prefetch_taps(tex, o.a, i);
    for (int c = 0; c < 3; ++c)
      if (mode[c][i]) prefetch_taps(tex, o.t[c], i);
  }
  for (int i = 0; i < m; ++i) {
    T A[3] = {T(0), T(0), T(0)};
    if (reads_a[i]) tex.read3(o.a.tap(i), A);
    if (!rr.hit[i]) {
      for (int c = 0; c < 3; ++c) col[i][c] = A[c];
      continue;
    }
    for (int c = 0; c < 3; ++c) {
      T v = mode[c][i] ? tex.read(o.t[c].tap(i), c) * wt[c][i] : (black ? T(0) : A[c]);
      if (fresnel) v = W[i] * A[c] + (T(1) - W[i]) * v;
      col[i][c] = v;
    }
  }
}

// diffenv.optics.fresnel_dielectric_cos: the exact unpolarised reflectance from d = dot(N, I).
template <typename S>
inline S fresnel_dielectric_s(const S& d, const S& eta) {
  using T = decltype(value(d));
  S c = value(d) >= 0 ? d : -d;  // jnp.abs: derivative sign(d), 1 at 0
  if (value(c) > T(1)) c = S(1);
  const S ct2 = S(1) - eta * eta * ((S(1) - c) * (S(1) + c));
  if (value(ct2) < 0) return S(1);
  const S ct = safe_sqrt_s(ct2);
  const S a = eta * c;
  const S ds = a + ct, dp = c + eta * ct;
  const S rs = value(ds) != 0 ? (a - ct) / ds : S(1);
  const S rp = value(dp) != 0 ? (c - eta * ct) / dp : S(1);
  return S(0.5) * (rs * rs + rp * rp);
}

// diffenv.inside.chain_xyz for one ray inside a sphere: the light its weight w carries out,
// sum_k w F_0 .. F_{k-1} (1 - F_k) env(exit_k), in channel ch, plus the TIR policy's term.
template <typename S, typename T>
inline S chain_s(const Texture<T>& tex, const Two<T>& two, const S* p0, const S* dir, S w, const S& inv_eta, bool black, int64_t ch) {
  S out(T(0)), p[3], cur[3];
  for (int i = 0; i < 3; ++i) p[i] = p0[i], cur[i] = dir[i];
  bool lost = false;
  for (int64_t step = 0; step <= two.bounces && !lost; ++step) {
    S hpos[3], N[3], T2[3];
    const bool mask = sphere_inner_hit(two.sphere, p, cur, hpos, N);
    const S d = dot3(N, cur);
    if (!mask) {  // no surface ahead: leaves unbent with all its weight (and carries nothing after)
      out = out + w * lookup_s(tex, cur, ch);
      w = S(0);
      lost = true;
      break;
    }
    const S F = fresnel_dielectric_s(d, inv_eta);
    refract_s(cur, N, inv_eta, d, T2);  // zero at TIR, where 1 - F = 0
    normalize_s(T2);
    out = out + (w * (S(1) - F)) * lookup_s(tex, T2, ch);
    w = w * F;
    const S two_d = S(2) * d;
    for (int i = 0; i < 3; ++i) p[i] = hpos[i], cur[i] = cur[i] - two_d * N[i];
  }
  if (!black && !lost) out = out + w * lookup_s(tex, cur, ch);
  return out;
}

// The dielectric model (diffenv.dielectric.shade_dielectric) for one hit ray: one interface, or
// two through the sphere (two.on); with S = Dual<T> also d col / d eta_c in jac[c][c].
template <typename S, typename T>
inline void shade_dielectric_ray(const Texture<T>& tex, const T* I_, const T* n_out, const T* pos, bool inside, const T* prm, bool black,
                                 const Two<T>& two, T* col, T (*jac)[6]) {
  const Entry<S, T> en(tex, I_, n_out, inside);
  const S *I = en.I, *N = en.N, *R = en.R, &d = en.d;
  for (int c = 0; c < 3; ++c) {
    const S eta = seeded(S(prm[c]), 0);
    const S e = inside ? inv_or_one(eta) : eta;
    const S F = fresnel_dielectric_s(d, e);
    S Tdir[3];
    refract_s(I, N, e, d, Tdir);
    normalize_s(Tdir);
    const T A = tex.read(en.ta, c);
    S v;
    if (!two.on) {
      v = F * S(A) + (S(1) - F) * lookup_s(tex, Tdir, c);
    } else {
      // From outside the reflection leaves and the refraction enters; from inside the other way round.
      v = inside ? (S(1) - F) * lookup_s(tex, Tdir, c) : F * S(A);
      const S P[3] = {S(pos[0]), S(pos[1]), S(pos[2])};
      v = v + chain_s(tex, two, P, inside ? R : Tdir, inside ? F : S(1) - F, inv_or_one(eta), black, c);
    }
    col[c] = value(v);
    if constexpr (!std::is_same_v<S, T>) {
      for (int j = 0; j < 6; ++j) jac[c][j] = T(0);
      jac[c][c] = v.d[0];
    }
  }
}

// The mean over a pixel's samples (rays s * P + p for s < spp) of the colours and, where jac is
// not null, of their Jacobian: shade_dielectric_ray for a hit of the dielectric, shade_ray2 for a
// hit of glass or Fresnel with two interfaces, else shade_ray (misses included: their colour is
// the background along the ray, with zero derivative). With jac, only the dielectric and two
// interfaces come here (one interface's Jacobians are the tiles', jacobian_row). rr: null, or
// with rays from a camera (spp 1) the pixel's image row from Rays::row, the pixel in lane `lane`
// (the rays of a row computed at once, in vectorized loops, not one call per pixel).
template <typename T>
inline void pixel_mean(const Texture<T>& tex, const Rays<T>& rays, const T* prm, int64_t model, bool black, const Two<T>& two, int64_t p,
                       int64_t P, int64_t spp, T* col, T (*jac)[6], const RowRays<T>* rr = nullptr, int lane = 0) {
  for (int64_t s = 0; s < spp; ++s) {
    Ray<T> ry;
    if (rr != nullptr) {
      for (int i = 0; i < 3; ++i) ry.d[i] = rr->d[i][lane], ry.n[i] = rr->n[i][lane], ry.pos[i] = rr->pos[i][lane];
      ry.hit = rr->hit[lane];
      ry.inside = rr->inside[lane];
    } else {
      rays.get(s * P + p, ry);
    }
    const bool second = two.on && ry.hit && (model == kGlass || model == kFresnel);
    T cr[3], jr[3][6];
    if (model == kDielectric && ry.hit) {
      if (jac == nullptr)
        shade_dielectric_ray<T>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, black, two, cr, jr);
      else
        shade_dielectric_ray<Dual<T>>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, black, two, cr, jr);
    } else if (jac == nullptr) {  // a miss of any model gets its background here
      if (second)
        shade_ray2<T>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, model, black, two, cr, jr);
      else
        shade_ray(tex, ry.d, ry.n, ry.hit, ry.inside, prm, model, black, cr);
    } else if (second) {
      shade_ray2<Dual<T>>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, model, black, two, cr, jr);
    } else {  // a miss (the dielectric's and two interfaces' hits are traced above)
      shade_ray(tex, ry.d, ry.n, ry.hit, ry.inside, prm, model, black, cr);
      for (int c = 0; c < 3; ++c)
        for (int j = 0; j < 6; ++j) jr[c][j] = T(0);
    }
    for (int c = 0; c < 3; ++c) {
      col[c] = s == 0 ? cr[c] : col[c] + cr[c];
      if (jac != nullptr)
        for (int j = 0; j < 6; ++j) jac[c][j] = s == 0 ? jr[c][j] : jac[c][j] + jr[c][j];
    }
  }
  const T count = T(spp);
  for (int c = 0; c < 3; ++c) {
    col[c] /= count;
    if (jac != nullptr)
      for (int j = 0; j < 6; ++j) jac[c][j] /= count;
  }
}

// The colours and Jacobians of the tiles of the band of rows r0 <= row < r1 (at most kTileSide):
// tile_jacobians, or where tiles is false (two interfaces, the dielectric) pixel_mean per pixel.
// Calls use(c0, tw, col, jac) per tile, left to right: slot i = (row - r0) * tw + (column - c0)
// holds 3 colours in col and 18 Jacobian entries in jac.
template <typename T, typename F>
inline void band_jacobians(const Texture<T>& tex, const Rays<T>& rays, const T* prm, int64_t model, bool black, const Two<T>& two,
                           bool tiles, int64_t P, int64_t width, int64_t spp, int64_t r0, int64_t r1, F use) {
  TileRays<T> taps;
  std::vector<T> buf(size_t(kTileRays) * 21);
  T* col = buf.data();
  T* jac = col + 3 * kTileRays;
  for (int64_t c0 = 0; c0 < width; c0 += kTileSide) {
    const int64_t tw = std::min<int64_t>(width, c0 + kTileSide) - c0;
    if (tiles) {
      tile_jacobians(tex, rays, prm, model, black, P, width, spp, r0, r1, c0, tw, taps, col, jac);
    } else {
      for (int64_t row = r0, i = 0; row < r1; ++row) {
        RowRays<T> rr;  // a camera's rays (spp 1) a row at a time
        if (rays.camera) rays.row(row * width + c0, tw, rr);
        for (int64_t p = row * width + c0, end = p + tw; p < end; ++p, ++i)
          pixel_mean(tex, rays, prm, model, black, two, p, P, spp, col + 3 * i, reinterpret_cast<T(*)[6]>(jac + 18 * i),
                     rays.camera ? &rr : nullptr, int(p - row * width - c0));
      }
    }
    use(c0, tw, col, jac);
  }
}

// Runs body(chunk) for chunk in [0, nchunks) on the caller and up to workers - 1 tasks of XLA's
// intra-op pool. Chunks are claimed from a shared counter, so the caller never waits for a task
// that has not started: it finishes every unclaimed chunk itself, then waits for the claimed ones.
// Tasks that start late find no chunk and touch nothing but the shared state they co-own.
template <typename F>
void parallel_chunks(ffi::ThreadPool& pool, int64_t nchunks, F body) {
  int64_t workers = std::min<int64_t>(pool.num_threads(), nchunks);
  if (workers <= 1) {
    for (int64_t i = 0; i < nchunks; ++i) body(i);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0};
    int64_t done = 0;
    std::mutex mu;
    std::condition_variable cv;
  };
  auto st = std::make_shared<State>();
  auto work = [st, nchunks, body]() {
    for (;;) {
      const int64_t i = st->next.fetch_add(1);
      if (i >= nchunks) return;
      body(i);
      std::lock_guard<std::mutex> lock(st->mu);
      if (++st->done == nchunks) st->cv.notify_all();
    }
  };
  for (int64_t w = 1; w < workers; ++w) pool.Schedule(decltype(work)(work));
  work();
  std::unique_lock<std::mutex> lock(st->mu);
  st->cv.wait(lock, [&] { return st->done == nchunks; });
}

struct Attrs {
  int64_t model, filter, tir, size, spp, width, height;
  double th, aspect;  // the camera's tan(fov_y / 2) and width / height (rays computed from a view)
};

// The checks and the loop shared by both targets; jac is null for the colours only.
template <typename T>
ffi::Error run(ffi::ThreadPool& pool, const Rays<T>& rays, int64_t n, const Texture<T>& tex, const T* prm, size_t n_prm, T* o, size_t n_out,
               T* jac, size_t n_jac, Attrs a, const Two<T>& two) {
  const int64_t P = n / a.spp;
  if (n_out != size_t(3 * P) || (jac != nullptr && n_jac != size_t(18 * P)))
    return ffi::Error::InvalidArgument("diffenv_shade: the outputs are not (P, 3) and (P, 3, 6)");
  if (n_prm != 6) return ffi::Error::InvalidArgument("diffenv_shade: params must have 6 values");
  const T count = T(a.spp);
  const int64_t spp = a.spp, width = a.width, model = a.model;
  const bool black = a.tir == 1;
  // Pixels go in bands of kTile rows, each band in kTile x kTile tiles: neighbouring pixels look up
  // neighbouring texels, and a tile's texels stay in cache (row order cost 1.3-2x at 512^2).
  constexpr int64_t kTile = kTileSide;
  const int64_t H = P / width;
  const int64_t nbands = (H + kTile - 1) / kTile;
  if (jac == nullptr && !two.on && model != kDielectric) {
    // Colours only: per tile and sample, locate every ray's taps (a tile row at a time, in
    // vectorized loops: locate_rays) and prefetch their texels, then read them (the reads of one
    // ray no longer wait for its own locates).
    parallel_chunks(pool, nbands, [=](int64_t band) {
      TileRays<T> taps;
      T acc[kTile * kTile][3], A[kTile * kTile][3], col[kTile * kTile][3];
      const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
      for (int64_t c0 = 0; c0 < width; c0 += kTile) {
        const int64_t c1 = std::min(width, c0 + kTile), tw = c1 - c0;
        const int m = int((r1 - r0) * tw);
        // Tile slot i = (row - r0) * tw + (column - c0), walked row by row (no integer division).
        for (int64_t s = 0; s < spp; ++s) {
          RowRays<T> rr[kTile];
          locate_tile(tex, rays, prm, model, black, false, s, P, width, r0, r1, c0, tw, taps, rr);
          read_tile(tex, taps, m, black, A, col);
          for (int i = 0; i < m; ++i)
            for (int c = 0; c < 3; ++c) acc[i][c] = s == 0 ? col[i][c] : acc[i][c] + col[i][c];
        }
        for (int64_t row = r0, i = 0; row < r1; ++row) {
          for (int64_t p = row * width + c0, end = p + tw; p < end; ++p, ++i)
            for (int c = 0; c < 3; ++c) o[3 * p + c] = spp == 1 ? acc[i][c] : acc[i][c] / count;  // x / 1 == x
        }
      }
    });
    return ffi::Error::Success();
  }
  if (jac != nullptr && !two.on && model != kDielectric) {
    // Colours and Jacobians, one interface: tile_jacobians (the taps located in vectorized loops).
    parallel_chunks(pool, nbands, [=](int64_t band) {
      const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
      band_jacobians(tex, rays, prm, model, black, two, true, P, width, spp, r0, r1, [=](int64_t c0, int64_t tw, const T* col, const T* jc) {
        for (int64_t row = r0, i = 0; row < r1; ++row)
          for (int64_t p = row * width + c0, end = p + tw; p < end; ++p, ++i) {
            for (int c = 0; c < 3; ++c) o[3 * p + c] = col[3 * i + c];
            for (int k = 0; k < 18; ++k) jac[18 * p + k] = jc[18 * i + k];
          }
      });
    });
    return ffi::Error::Success();
  }
  if (jac == nullptr && two.on && rays.camera && (model == kGlass || model == kFresnel)) {
    // Colours with two interfaces from a camera: a tile row at a time (two_row_colours).
    parallel_chunks(pool, nbands, [=](int64_t band) {
      TileRays<T> taps;
      const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
      for (int64_t c0 = 0; c0 < width; c0 += kTile) {
        const int64_t c1 = std::min(width, c0 + kTile);
        for (int64_t row = r0; row < r1; ++row) {
          RowRays<T> rr;
          T col[kTileSide][3];
          rays.row(row * width + c0, c1 - c0, rr);
          two_row_colours(tex, rr, int(c1 - c0), prm, model, black, two, taps, col);
          for (int64_t cl = c0; cl < c1; ++cl)
            for (int c = 0; c < 3; ++c) o[3 * (row * width + cl) + c] = col[cl - c0][c];
        }
      }
    });
    return ffi::Error::Success();
  }
  parallel_chunks(pool, nbands, [=](int64_t band) {
    const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
    for (int64_t c0 = 0; c0 < width; c0 += kTile) {
      const int64_t c1 = std::min(width, c0 + kTile);
      for (int64_t row = r0; row < r1; ++row) {
        RowRays<T> rr;  // a camera's rays (spp 1) a row at a time
        if (rays.camera) rays.row(row * width + c0, c1 - c0, rr);
        for (int64_t cl = c0; cl < c1; ++cl) {
          const int64_t p = row * width + cl;
          T col[3], jc[3][6];
          pixel_mean(tex, rays, prm, model, black, two, p, P, spp, col, jac == nullptr ? nullptr : jc, rays.camera ? &rr : nullptr,
                     int(cl - c0));
          for (int c = 0; c < 3; ++c) {
            o[3 * p + c] = col[c];
            if (jac != nullptr)
              for (int j = 0; j < 6; ++j) jac[18 * p + 6 * c + j] = jc[c][j];
          }
        }
      }
    }
  });
  return ffi::Error::Success();
}

// The normal-equation sums of a tile (band_jacobians' slots): per pixel p and channel c, the
// residual r = w (colour - target) and the derivatives e = w d colour / d eta_c and f_k =
// w d colour / d prm_{3 + k} (bias, scale, power), with w = sw[p], all in double. A channel's
// colour depends on no other channel's eta: every path leaves those Jacobian entries exactly 0,
// so J^T J has no eta-eta cross terms and the channels' own-eta sums run over their rows alone.
// Into acc (kSums: cost, J^T r (6), J^T J's upper triangle row by row): cost += sum r^2 / 2,
// (J^T r)_c += sum_c e r, (J^T r)_{3 + k} += sum f_k r, (J^T J)_cc += sum_c e^2, (J^T J)_{c, 3 + k}
// += sum_c e f_k, (J^T J)_{3 + j, 3 + k} += sum f_j f_k. Each sum runs in 4 lanes (the pixels
// padded with zeros to a multiple of 4), and the lanes are added in a fixed order.
// rows: scratch for 15 * kTileRays doubles.
constexpr int kSums = 1 + 6 + 21;
typedef double v4d __attribute__((vector_size(32)));

constexpr int upper(int j, int k) { return 7 + j * 6 - j * (j - 1) / 2 + (k - j); }  // acc's slot of (J^T J)_jk, j <= k

inline v4d load4(const double* p) {
  v4d v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline double lanes(const v4d& v) { return (v[0] + v[1]) + (v[2] + v[3]); }

template <typename T>
inline void tile_normal_sums(const T* col, const T* jac, const T* sw, const T* target, int64_t width, int64_t r0, int64_t r1, int64_t c0,
                             int64_t tw, double* rows, double* acc) {
  const int64_t m = (r1 - r0) * tw, m4 = (m + 3) / 4 * 4, n = 3 * m4;
  // Row blocks of n = 3 m4 (channel c's pixels at c m4 ..): r, e, f_0, f_1, f_2.
  double *R = rows, *E = rows + n, *F[3] = {rows + 2 * n, rows + 3 * n, rows + 4 * n};
  for (int64_t row = r0, i = 0; row < r1; ++row)
    for (int64_t p = row * width + c0, end = p + tw; p < end; ++p, ++i) {
      const double w = double(sw[p]);
      for (int c = 0; c < 3; ++c) {
        const T* jc = jac + 18 * i + 6 * c;
        R[c * m4 + i] = w * (double(col[3 * i + c]) - double(target[3 * p + c]));
        E[c * m4 + i] = w * double(jc[c]);
        for (int k = 0; k < 3; ++k) F[k][c * m4 + i] = w * double(jc[3 + k]);
      }
    }
  for (int c = 0; c < 3; ++c)
    for (int64_t i = m; i < m4; ++i) {
      R[c * m4 + i] = E[c * m4 + i] = 0.0;
      for (int k = 0; k < 3; ++k) F[k][c * m4 + i] = 0.0;
    }
  const v4d zero = {0.0, 0.0, 0.0, 0.0};
  v4d rr = zero, fr[3] = {zero, zero, zero}, ff[6] = {zero, zero, zero, zero, zero, zero};
  for (int64_t q = 0; q < n; q += 4) {  // the sums over every channel
    const v4d r = load4(R + q), f0 = load4(F[0] + q), f1 = load4(F[1] + q), f2 = load4(F[2] + q);
    rr += 0.5 * r * r;
    fr[0] += f0 * r, fr[1] += f1 * r, fr[2] += f2 * r;
    ff[0] += f0 * f0, ff[1] += f0 * f1, ff[2] += f0 * f2, ff[3] += f1 * f1, ff[4] += f1 * f2, ff[5] += f2 * f2;
  }
  acc[0] += lanes(rr);
  for (int k = 0; k < 3; ++k) acc[1 + 3 + k] += lanes(fr[k]);
  for (int j = 0, t = 0; j < 3; ++j)
    for (int k = j; k < 3; ++k, ++t) acc[upper(3 + j, 3 + k)] += lanes(ff[t]);
  for (int c = 0; c < 3; ++c) {  // each channel's own eta
    v4d ee = zero, er = zero, ef[3] = {zero, zero, zero};
    for (int64_t q = c * m4, end = q + m4; q < end; q += 4) {
      const v4d e = load4(E + q);
      ee += e * e;
      er += e * load4(R + q);
      for (int k = 0; k < 3; ++k) ef[k] += e * load4(F[k] + q);
    }
    acc[1 + c] += lanes(er);
    acc[upper(c, c)] += lanes(ee);
    for (int k = 0; k < 3; ++k) acc[upper(c, 3 + k)] += lanes(ef[k]);
  }
}

// The fit's normal-equation terms of one view: r = sw * (colour - target) per pixel and channel,
// J = sw * d colour / d prm; cost = r.r / 2, g = J^T r (6), H = J^T J (6 x 6). Summed in double,
// per band of rows and then band after band (the same sums whatever the thread count).
template <typename T>
ffi::Error normal_terms(ffi::ThreadPool& pool, const Rays<T>& rays, int64_t n, const Texture<T>& tex, const T* prm, const T* target,
                        const T* sw, T* cost, T* g, T* H, Attrs a, const Two<T>& two) {
  const int64_t P = n / a.spp, width = a.width, H_ = P / width, spp = a.spp, model = a.model;
  const bool black = a.tir == 1;
  constexpr int64_t kRows = kTileSide;
  const int64_t nbands = (H_ + kRows - 1) / kRows;
  constexpr int kTerms = 1 + 6 + 36;
  std::vector<double> part(size_t(nbands) * kTerms, 0.0);
  double* parts = part.data();
  // Tile by tile (band_jacobians: for one interface, not the dielectric, the taps located in the
  // colour path's vectorized loops, prefetched, and the reflections read before the Jacobians); each tile's
  // sums in tile_normal_sums' fixed order, then tile after tile: the same sums whatever the
  // thread count.
  const bool tiles = !two.on && model != kDielectric;
  parallel_chunks(pool, nbands, [=](int64_t band) {
    double acc[kSums] = {};
    std::vector<double> rows(size_t(15 * kTileRays));
    const int64_t r0 = band * kRows, r1 = std::min(H_, r0 + kRows);
    band_jacobians(tex, rays, prm, model, black, two, tiles, P, width, spp, r0, r1, [&](int64_t c0, int64_t tw, const T* col, const T* jac) {
      tile_normal_sums(col, jac, sw, target, width, r0, r1, c0, tw, rows.data(), acc);
    });
    double* out = parts + band * kTerms;  // H's lower triangle a copy of the upper
    for (int k = 0; k < 7; ++k) out[k] = acc[k];
    for (int j = 0; j < 6; ++j)
      for (int k = j; k < 6; ++k) out[7 + 6 * j + k] = out[7 + 6 * k + j] = acc[upper(j, k)];
  });
  double tot[kTerms] = {};
  for (int64_t b = 0; b < nbands; ++b)
    for (int k = 0; k < kTerms; ++k) tot[k] += parts[b * kTerms + k];
  cost[0] = T(tot[0]);
  for (int j = 0; j < 6; ++j) g[j] = T(tot[1 + j]);
  for (int k = 0; k < 36; ++k) H[k] = T(tot[7 + k]);
  return ffi::Error::Success();
}

// The attributes' ranges, and the texture from table (N, C >= 3) and border: border empty means a
// padded table (at least six (S + 2)^2 faces); otherwise table is exactly the six S^2 faces and
// border their (6 (4 S + 4), C) borders.
template <ffi::DataType DT>
ffi::Error make_texture(ffi::Buffer<DT>& table, ffi::Buffer<DT>& border, const Attrs& a, Texture<ffi::NativeType<DT>>& tex) {
  if (a.model < kSkybox || a.model > kDielectric || a.filter < 0 || a.filter > 1 || a.tir < 0 || a.tir > 1 || a.size < 1)
    return ffi::Error::InvalidArgument("diffenv kernel: bad attribute");
  const auto td = table.dimensions();
  const int64_t S = a.size, P = S + 2;
  if (td.size() != 2 || td[1] < 3) return ffi::Error::InvalidArgument("diffenv kernel: the table must be (N, C >= 3)");
  const bool padded = border.element_count() == 0;
  if (padded && td[0] < 6 * P * P) return ffi::Error::InvalidArgument("diffenv kernel: the table is smaller than six padded faces");
  if (!padded) {
    const auto bd = border.dimensions();
    if (td[0] != 6 * S * S) return ffi::Error::InvalidArgument("diffenv kernel: with a border, the table must be the six S^2 faces");
    if (bd.size() != 2 || bd[0] != 6 * (4 * S + 4) || bd[1] != td[1])
      return ffi::Error::InvalidArgument("diffenv kernel: the border must be (6 (4 S + 4), C)");
  }
  tex = Texture<ffi::NativeType<DT>>{table.typed_data(), padded ? nullptr : border.typed_data(), td[1], S, a.filter == 1};
  return ffi::Error::Success();
}

// The rays from dirs, normal (n, 3), mask, inside (n,) and, with two interfaces, position (n, 3)
// (position null for one); or, where view is not empty, from the view: eye (3), basis (9) and for
// a sphere its centre and radius (4 more), at spp = 1 over width x height pixels, with dirs,
// normal, mask, inside and position empty. Sets n, the ray count.
template <ffi::DataType DT>
ffi::Error make_rays(ffi::Buffer<DT>& dirs, ffi::Buffer<DT>& normal, ffi::Buffer<ffi::PRED>& mask, ffi::Buffer<ffi::PRED>& inside,
                     ffi::Buffer<DT>& view, ffi::Buffer<DT>* position, const Attrs& a, Rays<ffi::NativeType<DT>>& rays, int64_t& n) {
  using T = ffi::NativeType<DT>;
  if (a.spp < 1 || a.width < 1) return ffi::Error::InvalidArgument("diffenv kernel: bad attribute");
  rays = Rays<T>{};
  const size_t nv = view.element_count();
  if (nv != 0) {
    if (nv != 12 && nv != 16) return ffi::Error::InvalidArgument("diffenv kernel: the view must be eye, basis (12) and a sphere (16)");
    if (a.spp != 1 || a.height < 1 || dirs.element_count() + normal.element_count() + mask.element_count() + inside.element_count() != 0 ||
        (position != nullptr && position->element_count() != 0))
      return ffi::Error::InvalidArgument("diffenv kernel: rays from a view need spp 1, a height and no ray inputs");
    const T* v = view.typed_data();
    rays.camera = true;
    rays.object = nv == 16;
    for (int i = 0; i < 3; ++i) rays.eye[i] = v[i];
    for (int i = 0; i < 9; ++i) rays.basis[i] = v[3 + i];
    if (rays.object) rays.sphere = Sphere<T>{{v[12], v[13], v[14]}, v[15], T(0)};
    rays.th = T(a.th);
    rays.aspect = T(a.aspect);
    rays.W = a.width;
    rays.H = a.height;
    n = a.width * a.height;
    return ffi::Error::Success();
  }
  n = static_cast<int64_t>(mask.element_count());
  if (n % (a.spp * a.width) != 0) return ffi::Error::InvalidArgument("diffenv kernel: the ray count is not a multiple of spp * width");
  if (dirs.element_count() != size_t(3 * n) || normal.element_count() != size_t(3 * n) || inside.element_count() != size_t(n))
    return ffi::Error::InvalidArgument("diffenv kernel: dirs, normal, mask and inside disagree in size");
  if (position != nullptr && position->element_count() != size_t(3 * n))
    return ffi::Error::InvalidArgument("diffenv_shade2: position is not (spp, P, 3)");
  rays.I = dirs.typed_data();
  rays.N = normal.typed_data();
  rays.hit = mask.typed_data();
  rays.ins = inside.typed_data();
  rays.pos = position == nullptr ? nullptr : position->typed_data();
  return ffi::Error::Success();
}

// The two-interface targets' sphere (4,) = centre, radius, and attributes bounces (max_bounces),
// exit (1: Fresnel-weighted exit) and eps (rel_eps: the next hit is searched from eps * radius on).
template <ffi::DataType DT>
ffi::Error make_two(ffi::Buffer<DT>& sphere, int64_t bounces, int64_t exit, double eps, Two<ffi::NativeType<DT>>& two) {
  using T = ffi::NativeType<DT>;
  if (sphere.element_count() != 4) return ffi::Error::InvalidArgument("diffenv_shade2: sphere must have 4 values (centre, radius)");
  if (bounces < 0 || exit < 0 || exit > 1 || !(eps >= 0)) return ffi::Error::InvalidArgument("diffenv_shade2: bad attribute");
  const T* sph = sphere.typed_data();
  two.on = true;
  two.sphere = Sphere<T>{{sph[0], sph[1], sph[2]}, sph[3], T(eps) * sph[3]};
  two.bounces = bounces;
  two.exit_fresnel = exit == 1;
  return ffi::Error::Success();
}

// Every target's inputs: the rays (make_rays), the texture (make_texture), params (6,).
template <ffi::DataType DT>
struct Inputs {
  ffi::Buffer<DT> dirs, normal;
  ffi::Buffer<ffi::PRED> mask, inside;
  ffi::Buffer<DT> table, border, view, params;
};

// Every target's texture and rays from its inputs (make_texture, make_rays); n is the ray count.
template <ffi::DataType DT>
ffi::Error texture_and_rays(Inputs<DT>& in, ffi::Buffer<DT>* position, const Attrs& a, Texture<ffi::NativeType<DT>>& tex,
                            Rays<ffi::NativeType<DT>>& rays, int64_t& n) {
  ffi::Error e = make_texture(in.table, in.border, a, tex);
  if (e.failure()) return e;
  return make_rays(in.dirs, in.normal, in.mask, in.inside, in.view, position, a, rays, n);
}

// The colour targets: jac (P, 3, 6) is null for the colours only; position is null and two off for
// one interface.
template <ffi::DataType DT>
ffi::Error shade_call(ffi::ThreadPool& pool, Inputs<DT>& in, ffi::Buffer<DT>* position, ffi::ResultBuffer<DT>& out, ffi::NativeType<DT>* jac,
                      size_t n_jac, Attrs a, const Two<ffi::NativeType<DT>>& two) {
  Texture<ffi::NativeType<DT>> tex{};
  Rays<ffi::NativeType<DT>> rays{};
  int64_t n = 0;
  ffi::Error e = texture_and_rays(in, position, a, tex, rays, n);
  if (e.failure()) return e;
  return run(pool, rays, n, tex, in.params.typed_data(), in.params.element_count(), out->typed_data(), out->element_count(), jac, n_jac, a,
             two);
}

// The normal-equation targets (position null and two off for one interface).
template <ffi::DataType DT>
ffi::Error normal_call(ffi::ThreadPool& pool, Inputs<DT>& in, ffi::Buffer<DT>* position, ffi::Buffer<DT>& target, ffi::Buffer<DT>& sw,
                       ffi::ResultBuffer<DT>& cost, ffi::ResultBuffer<DT>& g, ffi::ResultBuffer<DT>& H, Attrs a,
                       const Two<ffi::NativeType<DT>>& two) {
  Texture<ffi::NativeType<DT>> tex{};
  Rays<ffi::NativeType<DT>> rays{};
  int64_t n = 0;
  ffi::Error e = texture_and_rays(in, position, a, tex, rays, n);
  if (e.failure()) return e;
  if (in.params.element_count() != 6 || target.element_count() != size_t(3 * (n / a.spp)) || sw.element_count() != size_t(n / a.spp) ||
      cost->element_count() != 1 || g->element_count() != 6 || H->element_count() != 36)
    return ffi::Error::InvalidArgument("diffenv_normal: the buffers disagree in size");
  return normal_terms(pool, rays, n, tex, in.params.typed_data(), target.typed_data(), sw.typed_data(), cost->typed_data(), g->typed_data(),
                      H->typed_data(), a, two);
}

#define DIFFENV_IN(DT)                                                                                                           \
  ffi::Buffer<DT> dirs, ffi::Buffer<DT> normal, ffi::Buffer<ffi::PRED> mask, ffi::Buffer<ffi::PRED> inside, ffi::Buffer<DT> table, \
      ffi::Buffer<DT> border, ffi::Buffer<DT> view, ffi::Buffer<DT> params
#define DIFFENV_IN_ARGS dirs, normal, mask, inside, table, border, view, params
#define DIFFENV_ATTR_PARAMS int64_t model, int64_t filter, int64_t tir, int64_t size, int64_t spp, int64_t width, int64_t height, double th, double aspect
#define DIFFENV_ATTR_VALUES Attrs{model, filter, tir, size, spp, width, height, th, aspect}

template <ffi::DataType DT>
ffi::Error shade_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::ResultBuffer<DT> out, DIFFENV_ATTR_PARAMS) {
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return shade_call(pool, in, static_cast<ffi::Buffer<DT>*>(nullptr), out, nullptr, 0, DIFFENV_ATTR_VALUES, Two<ffi::NativeType<DT>>{});
}

template <ffi::DataType DT>
ffi::Error shade_jac_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::ResultBuffer<DT> out, ffi::ResultBuffer<DT> jac, DIFFENV_ATTR_PARAMS) {
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return shade_call(pool, in, static_cast<ffi::Buffer<DT>*>(nullptr), out, jac->typed_data(), jac->element_count(), DIFFENV_ATTR_VALUES, Two<ffi::NativeType<DT>>{});
}

template <ffi::DataType DT>
ffi::Error normal_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> target, ffi::Buffer<DT> sw, ffi::ResultBuffer<DT> cost,
                       ffi::ResultBuffer<DT> g, ffi::ResultBuffer<DT> H, DIFFENV_ATTR_PARAMS) {
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return normal_call(pool, in, static_cast<ffi::Buffer<DT>*>(nullptr), target, sw, cost, g, H, DIFFENV_ATTR_VALUES, Two<ffi::NativeType<DT>>{});
}

// The two-interface targets take two more inputs, position (spp, P, 3), the first hits (empty with
// a view), and sphere (4,), and attributes bounces, exit and eps (make_two).
template <ffi::DataType DT>
ffi::Error shade2_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> position, ffi::Buffer<DT> sphere, ffi::ResultBuffer<DT> out,
                       DIFFENV_ATTR_PARAMS, int64_t bounces, int64_t exit, double eps) {
  Two<ffi::NativeType<DT>> two{};
  ffi::Error e = make_two(sphere, bounces, exit, eps, two);
  if (e.failure()) return e;
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return shade_call(pool, in, &position, out, nullptr, 0, DIFFENV_ATTR_VALUES, two);
}

template <ffi::DataType DT>
ffi::Error shade2_jac_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> position, ffi::Buffer<DT> sphere, ffi::ResultBuffer<DT> out,
                           ffi::ResultBuffer<DT> jac, DIFFENV_ATTR_PARAMS, int64_t bounces, int64_t exit, double eps) {
  Two<ffi::NativeType<DT>> two{};
  ffi::Error e = make_two(sphere, bounces, exit, eps, two);
  if (e.failure()) return e;
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return shade_call(pool, in, &position, out, jac->typed_data(), jac->element_count(), DIFFENV_ATTR_VALUES, two);
}

template <ffi::DataType DT>
ffi::Error normal2_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> position, ffi::Buffer<DT> sphere, ffi::Buffer<DT> target,
                        ffi::Buffer<DT> sw, ffi::ResultBuffer<DT> cost, ffi::ResultBuffer<DT> g, ffi::ResultBuffer<DT> H, DIFFENV_ATTR_PARAMS,
                        int64_t bounces, int64_t exit, double eps) {
  Two<ffi::NativeType<DT>> two{};
  ffi::Error e = make_two(sphere, bounces, exit, eps, two);
  if (e.failure()) return e;
  Inputs<DT> in{DIFFENV_IN_ARGS};
  return normal_call(pool, in, &position, target, sw, cost, g, H, DIFFENV_ATTR_VALUES, two);
}

}  // namespace

// Whether this CPU has the instructions the library was compiled for (-march=native on another
// machine would die of SIGILL): diffenv.kernel asks before registering. Compiled for the baseline.
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
extern "C" __attribute__((target("arch=x86-64"))) int DiffenvCpuSupported() {
  __builtin_cpu_init();
  int ok = 1;
#ifdef __SSE4_2__
  ok &= __builtin_cpu_supports("sse4.2") ? 1 : 0;
#endif
#ifdef __AVX__
  ok &= __builtin_cpu_supports("avx") ? 1 : 0;
#endif
#ifdef __AVX2__
  ok &= __builtin_cpu_supports("avx2") ? 1 : 0;
#endif
#ifdef __FMA__
  ok &= __builtin_cpu_supports("fma") ? 1 : 0;
#endif
#ifdef __BMI2__
  ok &= __builtin_cpu_supports("bmi2") ? 1 : 0;
#endif
#ifdef __AVX512F__
  ok &= __builtin_cpu_supports("avx512f") ? 1 : 0;
#endif
  return ok;
}
#else
extern "C" int DiffenvCpuSupported() { return 1; }
#endif

#define DIFFENV_ARGS(DT)                                                                                                \
  ffi::Ffi::Bind()                                                                                                      \
      .Ctx<ffi::ThreadPool>()                                                                                           \
      .Arg<ffi::Buffer<DT>>()                                                                                           \
      .Arg<ffi::Buffer<DT>>()                                                                                           \
      .Arg<ffi::Buffer<ffi::PRED>>()                                                                                    \
      .Arg<ffi::Buffer<ffi::PRED>>()                                                                                    \
      .Arg<ffi::Buffer<DT>>()                                                                                           \
      .Arg<ffi::Buffer<DT>>()                                                                                           \
      .Arg<ffi::Buffer<DT>>()                                                                                           \
      .Arg<ffi::Buffer<DT>>()

#define DIFFENV_ATTRS \
  .Attr<int64_t>("model").Attr<int64_t>("filter").Attr<int64_t>("tir").Attr<int64_t>("size").Attr<int64_t>("spp").Attr<int64_t>("width") \
      .Attr<int64_t>("height").Attr<double>("th").Attr<double>("aspect")

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeF32, shade_impl<ffi::F32>, DIFFENV_ARGS(ffi::F32).Ret<ffi::Buffer<ffi::F32>>() DIFFENV_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeF64, shade_impl<ffi::F64>, DIFFENV_ARGS(ffi::F64).Ret<ffi::Buffer<ffi::F64>>() DIFFENV_ATTRS);
// The normal-equation targets' extra inputs (target, sw) and outputs (cost, g, H).
#define DIFFENV_NORMAL_IO(DT) \
  .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>()
#define DIFFENV_NORMAL(DT) DIFFENV_ARGS(DT) DIFFENV_NORMAL_IO(DT) DIFFENV_ATTRS

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvNormalF32, normal_impl<ffi::F32>, DIFFENV_NORMAL(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvNormalF64, normal_impl<ffi::F64>, DIFFENV_NORMAL(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeJacF32, shade_jac_impl<ffi::F32>,
                              DIFFENV_ARGS(ffi::F32).Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>() DIFFENV_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeJacF64, shade_jac_impl<ffi::F64>,
                              DIFFENV_ARGS(ffi::F64).Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>() DIFFENV_ATTRS);

#define DIFFENV_TWO(DT) .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()
#define DIFFENV_TWO_ATTRS DIFFENV_ATTRS.Attr<int64_t>("bounces").Attr<int64_t>("exit").Attr<double>("eps")

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2F32, shade2_impl<ffi::F32>,
                              DIFFENV_ARGS(ffi::F32) DIFFENV_TWO(ffi::F32).Ret<ffi::Buffer<ffi::F32>>() DIFFENV_TWO_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2F64, shade2_impl<ffi::F64>,
                              DIFFENV_ARGS(ffi::F64) DIFFENV_TWO(ffi::F64).Ret<ffi::Buffer<ffi::F64>>() DIFFENV_TWO_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2JacF32, shade2_jac_impl<ffi::F32>,
                              DIFFENV_ARGS(ffi::F32) DIFFENV_TWO(ffi::F32).Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  DIFFENV_TWO_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2JacF64, shade2_jac_impl<ffi::F64>,
                              DIFFENV_ARGS(ffi::F64) DIFFENV_TWO(ffi::F64).Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>()
                                  DIFFENV_TWO_ATTRS);
#define DIFFENV_NORMAL2(DT) DIFFENV_ARGS(DT) DIFFENV_TWO(DT) DIFFENV_NORMAL_IO(DT) DIFFENV_TWO_ATTRS

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvNormal2F32, normal2_impl<ffi::F32>, DIFFENV_NORMAL2(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvNormal2F64, normal2_impl<ffi::F64>, DIFFENV_NORMAL2(ffi::F64));
