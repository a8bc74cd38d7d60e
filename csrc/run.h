// diffenv's fused CPU kernel: the pass over the pixels on XLA's intra-op threads (run) and the
// normal-equation sums of a view (normal_terms).

#pragma once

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

#include "pixel.h"

namespace ffi = xla::ffi;

namespace {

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
  if (jac != nullptr && !two.on && model != kDielectric && rays.dN == nullptr) {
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
  if (jac == nullptr && two.on && (model == kGlass || model == kFresnel)) {
    // Colours with two interfaces, from a camera or given rays (a geometry pass): a tile row at a
    // time (two_row_colours), per sample, summed in pixel_mean's order and divided by the count.
    parallel_chunks(pool, nbands, [=](int64_t band) {
      TileRays<T> taps;
      const int64_t r0 = band * kTile, r1 = std::min(H, r0 + kTile);
      for (int64_t c0 = 0; c0 < width; c0 += kTile) {
        const int64_t c1 = std::min(width, c0 + kTile);
        for (int64_t row = r0; row < r1; ++row) {
          T acc[kTileSide][3], col[kTileSide][3];
          for (int64_t s = 0; s < spp; ++s) {  // a camera's rays: spp 1
            RowRays<T> rr;
            rays.row(s * P + row * width + c0, c1 - c0, rr);
            two_row_colours(tex, rr, int(c1 - c0), prm, model, black, two, taps, col);
            for (int64_t i = 0; i < c1 - c0; ++i)
              for (int c = 0; c < 3; ++c) acc[i][c] = s == 0 ? col[i][c] : acc[i][c] + col[i][c];
          }
          for (int64_t cl = c0; cl < c1; ++cl)
            for (int c = 0; c < 3; ++c) o[3 * (row * width + cl) + c] = acc[cl - c0][c] / count;  // x / 1 == x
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

}  // namespace
