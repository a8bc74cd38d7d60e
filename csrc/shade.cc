// diffenv's fused CPU shading kernel (an XLA FFI custom call; docs/conventions.md).
//
// One pass over the pixels computes what diffenv.shading.shade_channel computes for the
// renderer's fast path (one interface; Skybox, Mirror, Glass, Fresnel or dispersion; nearest or
// bilinear lookups in a padded texture), averaged over the camera's samples. Every operation is
// the reference's, in the same order and precision (no contraction into fused multiply-adds:
// built with -ffp-contract=off), so the two agree to rounding. Derivatives are not computed here:
// diffenv.kernel gives the call a JVP from the pure-JAX reference.
//
// Inputs (n = spp * P rays, P pixels):
//   dirs (spp, P, 3), normal (spp, P, 3) outward unit normals, mask (spp, P) and inside (spp, P)
//   booleans, table (N, C) the padded texel-major texture, params (6,) = eta (3, one per channel),
//   bias, scale, power. Output (P, 3).
// Attributes: model (0 skybox, 1 mirror, 2 glass, 3 fresnel), filter (0 nearest, 1 bilinear),
//   tir (0 reflect, 1 black), size (the face size S), spp, width (W: pixels are (H, W) row-major).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <limits>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

enum Model : int64_t { kSkybox = 0, kMirror = 1, kGlass = 2, kFresnel = 3 };

template <typename T>
struct Tap {
  int64_t base;  // flat texel index of the top-left tap
  T au, av;      // bilinear weights (unused for nearest)
  bool zero;     // a zero direction samples to 0
};

// diffenv.faces.face_st_xyz then the filter's index arithmetic (diffenv.sampling).
template <typename T>
inline Tap<T> locate(T rx, T ry, T rz, int64_t S, bool bilinear) {
  Tap<T> tap{0, T(0), T(0), !(rx != 0 || ry != 0 || rz != 0)};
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
    tap.au = std::min(std::max(au, T(0)), T(1));
    tap.av = std::min(std::max(av, T(0)), T(1));
    c = to_index(fu0, T(-1), Sf - T(1)) + 1;
    r = to_index(fv0, T(-1), Sf - T(1)) + 1;
  } else {
    c = to_index(std::floor(s * Sf), T(0), Sf - T(1)) + 1;
    r = to_index(std::floor(t * Sf), T(0), Sf - T(1)) + 1;
  }
  tap.base = (face * P + r) * P + c;
  return tap;
}

template <typename T>
struct Texture {
  const T* table;
  int64_t nc;       // channels per texel
  int64_t ntexels;  // rows of the table
  int64_t S;
  bool bilinear;

  inline T at(int64_t i, int64_t ch) const {
    i = std::min(std::max(i, int64_t(0)), ntexels - 1);
    return table[i * nc + ch];
  }

  inline T read(const Tap<T>& tp, int64_t ch) const {
    if (tp.zero) return T(0);
    if (!bilinear) return at(tp.base, ch);
    const int64_t P = S + 2;
    const T top = at(tp.base, ch) * (T(1) - tp.au) + at(tp.base + 1, ch) * tp.au;
    const T bot = at(tp.base + P, ch) * (T(1) - tp.au) + at(tp.base + P + 1, ch) * tp.au;
    return top * (T(1) - tp.av) + bot * tp.av;
  }

  inline T lookup(T x, T y, T z, int64_t ch) const { return read(locate(x, y, z, S, bilinear), ch); }
};

// diffenv.safemath.safe_pow and diffenv.optics.fresnel_from_base.
template <typename T>
inline T safe_pow(T x, T p) {
  return x > 0 ? std::pow(x, p) : (p == 0 ? T(1) : T(0));
}

template <typename T>
inline T fresnel_from_base(T base, T bias, T scale, T power) {
  const bool big = !std::isfinite(safe_pow(base, power));
  T w = bias + scale * safe_pow(big ? T(1) : base, power);
  if (big) w = scale > 0 ? T(1) : (scale < 0 ? T(0) : bias);
  return w < 0 ? T(0) : (w > 1 ? T(1) : w);
}

// The colour of one ray in channels 0..2 (diffenv.shading.shade_channel).
template <typename T>
inline void shade_ray(const Texture<T>& tex, const T* I, const T* n_out, bool hit, bool inside, const T* prm, int64_t model,
                      bool tir_black, T* col) {
  if (model == kSkybox) {
    const Tap<T> tp = locate(I[0], I[1], I[2], tex.S, tex.bilinear);
    for (int c = 0; c < 3; ++c) col[c] = tex.read(tp, c);
    return;
  }
  const T sgn = inside ? T(-1) : T(1);
  const T N[3] = {n_out[0] * sgn, n_out[1] * sgn, n_out[2] * sgn};
  const T d = N[0] * I[0] + N[1] * I[1] + N[2] * I[2];
  const T two_d = T(2) * d;
  T Ad[3];
  for (int i = 0; i < 3; ++i) Ad[i] = hit ? I[i] - two_d * N[i] : I[i];
  const Tap<T> ta = locate(Ad[0], Ad[1], Ad[2], tex.S, tex.bilinear);
  T A[3];
  for (int c = 0; c < 3; ++c) A[c] = tex.read(ta, c);
  if (model == kMirror || !hit) {
    for (int c = 0; c < 3; ++c) col[c] = A[c];
    return;
  }
  T w = T(0);
  if (model == kFresnel) w = fresnel_from_base(T(1) + d, prm[3], prm[4], prm[5]);
  for (int c = 0; c < 3; ++c) {
    T e = prm[c];
    if (inside) e = e != 0 ? T(1) / e : T(1);
    const T k = T(1) - e * e * (T(1) - d * d);
    T v;
    if (k < 0) {
      v = tir_black ? T(0) : A[c];
    } else {
      const T f = e * d + (k > 0 ? std::sqrt(k) : T(0));
      v = tex.lookup(e * I[0] - f * N[0], e * I[1] - f * N[1], e * I[2] - f * N[2], c);
    }
    col[c] = model == kFresnel ? w * A[c] + (T(1) - w) * v : v;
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

template <ffi::DataType DT>
ffi::Error shade_impl(ffi::ThreadPool pool, ffi::Buffer<DT> dirs, ffi::Buffer<DT> normal, ffi::Buffer<ffi::PRED> mask,
                      ffi::Buffer<ffi::PRED> inside, ffi::Buffer<DT> table, ffi::Buffer<DT> params, ffi::ResultBuffer<DT> out,
                      int64_t model, int64_t filter, int64_t tir, int64_t size, int64_t spp, int64_t width) {
  using T = ffi::NativeType<DT>;
  const int64_t n = static_cast<int64_t>(mask.element_count());
  if (spp < 1 || width < 1 || n % (spp * width) != 0) return ffi::Error::InvalidArgument("diffenv_shade: the ray count is not a multiple of spp");
  const int64_t P = n / spp;
  if (dirs.element_count() != size_t(3 * n) || normal.element_count() != size_t(3 * n) || inside.element_count() != size_t(n))
    return ffi::Error::InvalidArgument("diffenv_shade: dirs, normal, mask and inside disagree in size");
  if (out->element_count() != size_t(3 * P)) return ffi::Error::InvalidArgument("diffenv_shade: the output is not (P, 3)");
  if (params.element_count() != 6) return ffi::Error::InvalidArgument("diffenv_shade: params must have 6 values");
  auto tdims = table.dimensions();
  if (tdims.size() != 2 || tdims[1] < 3) return ffi::Error::InvalidArgument("diffenv_shade: the table must be (N, C >= 3)");
  if (model < kSkybox || model > kFresnel || filter < 0 || filter > 1 || tir < 0 || tir > 1 || size < 1)
    return ffi::Error::InvalidArgument("diffenv_shade: bad attribute");
  const Texture<T> tex{table.typed_data(), tdims[1], tdims[0], size, filter == 1};
  const T* I = dirs.typed_data();
  const T* Nrm = normal.typed_data();
  const bool* hit = mask.typed_data();
  const bool* ins = inside.typed_data();
  const T* prm = params.typed_data();
  T* o = out->typed_data();
  const T count = T(spp);
  // Pixels go in bands of kTile rows, each band in kTile x kTile tiles: neighbouring pixels look up
  // neighbouring texels, and a tile's texels stay in cache (row order cost 1.3-2x at 512^2).
  constexpr int64_t kTile = 16;
  const int64_t H = P / width;
  const int64_t nbands = (H + kTile - 1) / kTile;
  parallel_chunks(pool, nbands, [=](int64_t band) {
    const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
    for (int64_t c0 = 0; c0 < width; c0 += kTile) {
      const int64_t c1 = std::min(width, c0 + kTile);
      for (int64_t row = r0; row < r1; ++row) {
        for (int64_t col_ = c0; col_ < c1; ++col_) {
          const int64_t p = row * width + col_;
          T acc[3] = {T(0), T(0), T(0)};
          for (int64_t s = 0; s < spp; ++s) {
            const int64_t r = s * P + p;
            T col[3];
            shade_ray(tex, I + 3 * r, Nrm + 3 * r, hit[r], ins[r], prm, model, tir == 1, col);
            for (int c = 0; c < 3; ++c) acc[c] = s == 0 ? col[c] : acc[c] + col[c];
          }
          for (int c = 0; c < 3; ++c) o[3 * p + c] = acc[c] / count;
        }
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

#define DIFFENV_BIND(DT)                   \
  ffi::Ffi::Bind()                         \
      .Ctx<ffi::ThreadPool>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<ffi::PRED>>()       \
      .Arg<ffi::Buffer<ffi::PRED>>()       \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Ret<ffi::Buffer<DT>>()              \
      .Attr<int64_t>("model")              \
      .Attr<int64_t>("filter")             \
      .Attr<int64_t>("tir")                \
      .Attr<int64_t>("size")               \
      .Attr<int64_t>("spp")                \
      .Attr<int64_t>("width")

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeF32, shade_impl<ffi::F32>, DIFFENV_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeF64, shade_impl<ffi::F64>, DIFFENV_BIND(ffi::F64));
