// diffenv's fused CPU kernel: a camera's rays (Rays), and the colour path over a tile of rays as
// separate components, in loops the compiler vectorizes (locate, prefetch, read; the tile's Jacobians).

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>

#include "ray.h"

namespace {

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
  // shade_tan, shade2_tan: the geometry's tangents of the given rays, (4, n, 3) each (the
  // normal's and the hit point's; dP null for one interface, dN null otherwise), and n.
  const T *dN = nullptr, *dP = nullptr;
  int64_t n = 0;

  // Ray k's tangents (dN not null).
  inline void tangents(int64_t k, GeoSeeds<T>& gs) const {
    for (int j = 0; j < 4; ++j)
      for (int i = 0; i < 3; ++i) gs.dn[j][i] = dN[3 * (j * n + k) + i], gs.dp[j][i] = dP == nullptr ? T(0) : dP[3 * (j * n + k) + i];
  }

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
  // with their hit points where they have them (two interfaces). From a camera: the
  // reference's operations in its order, written without branches so that the loops vectorize.
  inline void row(int64_t k0, int64_t m, RowRays<T>& o) const {
    if (!camera) {
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = k0 + i;
        for (int j = 0; j < 3; ++j) o.d[j][i] = I[3 * k + j], o.n[j][i] = N[3 * k + j];
        o.hit[i] = hit[k];
        o.inside[i] = ins[k];
      }
      if (pos != nullptr)  // two interfaces: the hit points too
        for (int64_t i = 0; i < m; ++i)
          for (int j = 0; j < 3; ++j) o.pos[j][i] = pos[3 * (k0 + i) + j];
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

}  // namespace
