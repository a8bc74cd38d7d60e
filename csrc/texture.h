// diffenv's fused CPU kernel: the models' codes, a texel tap (Tap), the cube-map face rules (locate),
// and the texture the kernel reads (Texture: padded, or unpadded faces with their borders).

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>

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

}  // namespace
