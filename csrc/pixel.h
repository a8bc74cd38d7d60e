// diffenv's fused CPU kernel: two interfaces through a sphere (the exit trace, the dielectric's chain),
// and the per-pixel paths (pixel_mean, band_jacobians) for what the tile path does not cover.

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#include "tiles.h"

namespace {

// The sphere's next hit from inside (sphere_inner_hit): through the sphere with the pose's
// tangents where two carries one (shade2_tan) and S is a dual number, else through two.sphere.
template <typename S, typename T>
inline bool inner_hit(const Two<T>& two, const S* p, const S* dir, S* hpos, S* N) {
  if constexpr (!std::is_same_v<S, T>)
    if (two.tangent_sphere != nullptr) return sphere_inner_hit(*two.tangent_sphere, p, dir, hpos, N);
  return sphere_inner_hit(two.sphere, p, dir, hpos, N);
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
    const bool mask = inner_hit(two, p, cur, hpos, N);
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
// reflection R and its located tap, with I, N, R, d as S. The normal carries the tangents gs
// gives (the geometry's: shade2_tan), and through it d and R; without gs none does. The values are
// those computed in T, whatever S.
template <typename S, typename T>
struct Entry {
  Tap<T> ta;
  S I[3], N[3], R[3], d;
  Entry(const Texture<T>& tex, const T* I_, const T* n_out, bool inside, const GeoSeeds<T>* gs = nullptr) {
    const T sgn = inside ? T(-1) : T(1);
    const T Nt[3] = {n_out[0] * sgn, n_out[1] * sgn, n_out[2] * sgn};
    const T dt = Nt[0] * I_[0] + Nt[1] * I_[1] + Nt[2] * I_[2];
    const T two_d = T(2) * dt;
    const T Rt[3] = {I_[0] - two_d * Nt[0], I_[1] - two_d * Nt[1], I_[2] - two_d * Nt[2]};
    ta = tex.locate(Rt[0], Rt[1], Rt[2]);
    for (int i = 0; i < 3; ++i) I[i] = S(I_[i]), N[i] = S(Nt[i]), R[i] = S(Rt[i]);
    d = S(dt);
    if constexpr (!std::is_same_v<S, T>) {
      if (gs == nullptr) return;
      seed_vector(N, gs->dn, sgn);
      d = dot3(N, I);
      d.v = dt;
      const S two_d = S(2) * d;
      for (int i = 0; i < 3; ++i) R[i] = I[i] - two_d * N[i], R[i].v = Rt[i];
    }
  }
};

// The reflection's colour in channel c: the texel read at its located tap; with the geometry's
// tangents (gs) a lookup along R with its texel slope.
template <typename S, typename T>
inline S reflection_s(const Texture<T>& tex, const Entry<S, T>& en, const GeoSeeds<T>* gs, int64_t c) {
  if constexpr (!std::is_same_v<S, T>)
    if (gs != nullptr) return lookup_s(tex, en.R, c);
  return S(tex.read(en.ta, c));
}

// A dual number's slots as the Jacobian targets write them: jac[c][j] = d col[c] / d prm[j] (eta_c
// in slot 0, bias, scale, power in 1..3), or with the geometry's tangents (gs) jac[c][k] = slot k
// for k < 4 and 0 after.
template <typename T>
inline void write_slots(const Dual<T>& v, int c, bool geometry, bool fresnel_terms, T (*jac)[6]) {
  for (int j = 0; j < 6; ++j) jac[c][j] = T(0);
  if (geometry) {
    for (int k = 0; k < 4; ++k) jac[c][k] = v.d[k];
    return;
  }
  jac[c][c] = v.d[0];
  if (fresnel_terms)
    for (int j = 0; j < 3; ++j) jac[c][3 + j] = v.d[1 + j];
}

// The colour of one hit ray with two interfaces in channels 0..2 (glass or Fresnel), and with
// S = Dual<T> its Jacobian jac[c][j] = d col[c] / d prm[j] (prm = eta_0..2, bias, scale, power),
// or with the geometry's tangents gs (and the sphere's in two) the colour's tangents along them
// (write_slots).
template <typename S, typename T>
inline void shade_ray2(const Texture<T>& tex, const T* I_, const T* n_out, const T* pos, bool inside, const T* prm, int64_t model,
                       bool black, const Two<T>& two, T* col, T (*jac)[6], const GeoSeeds<T>* gs = nullptr) {
  const Entry<S, T> en(tex, I_, n_out, inside, gs);
  const S *I = en.I, *N = en.N, &d = en.d;
  S P[3] = {S(pos[0]), S(pos[1]), S(pos[2])};
  const int mslot = gs == nullptr ? 0 : -1;  // the material's slots (none with the geometry's tangents)
  if (gs != nullptr) seed_vector(P, gs->dp);
  const S fres[3] = {seed(S(prm[3]), mslot, 1), seed(S(prm[4]), mslot, 2), seed(S(prm[5]), mslot, 3)};
  const bool fresnel = model == kFresnel;
  const S w = fresnel ? fresnel_s(S(T(1)) + d, fres[0], fres[1], fres[2]) : S(0);
  S A3[3];  // the reflection's colour: for the Fresnel blend; glass reads it only at TIR
  if (fresnel && gs == nullptr) {  // the texels read once for the three channels
    T a3[3];
    tex.read3(en.ta, a3);
    for (int c = 0; c < 3; ++c) A3[c] = S(a3[c]);
  } else if (fresnel) {
    for (int c = 0; c < 3; ++c) A3[c] = reflection_s(tex, en, gs, c);
  }
  for (int c = 0; c < 3; ++c) {
    const S eta = seed(S(prm[c]), mslot, 0);
    const S e = inside ? inv_or_one(eta) : eta;
    S Tdir[3];
    S v;
    const bool tir = refract_s(I, N, e, d, Tdir);
    const S A = fresnel ? A3[c] : (tir && !black ? reflection_s(tex, en, gs, c) : S(0));
    if (tir) {
      v = black ? S(0) : A;
    } else if (inside) {  // arrived from inside: it has just left, along the refraction
      v = lookup_s(tex, Tdir, c);
    } else {
      normalize_s(Tdir);
      S out[3];
      const S weight = through_s(two, P, Tdir, inv_or_one(e), two.exit_fresnel && fresnel ? fres : nullptr, black, out);
      v = lookup_s(tex, out, c) * weight;
    }
    if (fresnel) v = w * A + (S(1) - w) * v;
    col[c] = value(v);
    if constexpr (!std::is_same_v<S, T>) write_slots(v, c, gs != nullptr, true, jac);
  }
}

// One interface's colour of a hit ray (shade_ray: locate_ray and read_ray) written once for S,
// with the geometry's tangents gs in its normal (shade_tan: a fit's free pose); jac gets the
// colours' tangents (write_slots). A mirror shows the reflection; glass refracts (at TIR the
// reflection, or black); Fresnel blends the two with the weight of d.
template <typename S, typename T>
inline void shade_ray1_tan(const Texture<T>& tex, const T* I_, const T* n_out, bool inside, const T* prm, int64_t model, bool black,
                           T* col, T (*jac)[6], const GeoSeeds<T>* gs) {
  const Entry<S, T> en(tex, I_, n_out, inside, gs);
  const S *I = en.I, *N = en.N, &d = en.d;
  const bool fresnel = model == kFresnel;
  const S w = fresnel ? fresnel_s(S(T(1)) + d, S(prm[3]), S(prm[4]), S(prm[5])) : S(0);
  for (int c = 0; c < 3; ++c) {
    S v;
    if (model == kMirror) {
      v = reflection_s(tex, en, gs, c);
    } else {
      const S eta(prm[c]);
      const S e = inside ? inv_or_one(eta) : eta;
      S Tdir[3];
      const bool tir = refract_s(I, N, e, d, Tdir);
      // The reflection is read where the colour uses it (needs_a): the blend, or TIR shown.
      const S A = fresnel || (tir && !black) ? reflection_s(tex, en, gs, c) : S(0);
      v = tir ? (black ? S(0) : A) : lookup_s(tex, Tdir, c);
      if (fresnel) v = w * A + (S(1) - w) * v;
    }
    col[c] = value(v);
    if constexpr (!std::is_same_v<S, T>) write_slots(v, c, true, false, jac);
  }
}

// shade_ray2's colours for the m <= 16 rays of one image row rr (from a camera, or given rays of
// one sample; misses included: the background along the ray) into col: first each hit ray's
// trace ray by ray (the refraction, and from outside the exit through the sphere, with its
// weight), then the reflections' and the exits' taps located in the vectorized loops of the
// one-interface tiles (locate_dirs) and their texels prefetched, and only then read (ray by ray,
// each lookup waited for its texels). Values are shade_ray2's: the same operations, and the
// tiles' locate is Texture::locate's.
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
  const T (*Pr)[16] = rr.pos;  // the hit points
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
    const bool mask = inner_hit(two, p, cur, hpos, N);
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
                                 const Two<T>& two, T* col, T (*jac)[6], const GeoSeeds<T>* gs = nullptr) {
  const Entry<S, T> en(tex, I_, n_out, inside, gs);
  const S *I = en.I, *N = en.N, *R = en.R, &d = en.d;
  const int mslot = gs == nullptr ? 0 : -1;  // the material's slot (none with the geometry's tangents)
  for (int c = 0; c < 3; ++c) {
    const S eta = seed(S(prm[c]), mslot, 0);
    const S e = inside ? inv_or_one(eta) : eta;
    const S F = fresnel_dielectric_s(d, e);
    S Tdir[3];
    refract_s(I, N, e, d, Tdir);
    normalize_s(Tdir);
    const S A = reflection_s(tex, en, gs, c);
    S v;
    if (!two.on) {
      v = F * A + (S(1) - F) * lookup_s(tex, Tdir, c);
    } else {
      // From outside the reflection leaves and the refraction enters; from inside the other way round.
      v = inside ? (S(1) - F) * lookup_s(tex, Tdir, c) : F * A;
      S P[3] = {S(pos[0]), S(pos[1]), S(pos[2])};
      if (gs != nullptr) seed_vector(P, gs->dp);
      v = v + chain_s(tex, two, P, inside ? R : Tdir, inside ? F : S(1) - F, inv_or_one(eta), black, c);
    }
    col[c] = value(v);
    if constexpr (!std::is_same_v<S, T>) write_slots(v, c, gs != nullptr, false, jac);
  }
}

// The mean over a pixel's samples (rays s * P + p for s < spp) of the colours and, where jac is
// not null, of their Jacobian: shade_dielectric_ray for a hit of the dielectric, shade_ray2 (with
// dual numbers) for a hit of glass or Fresnel with two interfaces, else shade_ray (misses
// included: their colour is the background along the ray, with zero derivative). What comes here
// (run, band_jacobians): the dielectric, with jac two interfaces, and rays with the geometry's
// tangents (shade_tan, shade2_tan: gs seeds the hits, one interface's through shade_ray1_tan);
// one interface's other colours and Jacobians, and two interfaces' colours alone, are the tiles'
// and tile rows'. rr: null, or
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
    GeoSeeds<T> seeds;
    const GeoSeeds<T>* gs = nullptr;
    if (rays.dN != nullptr && rr == nullptr && ry.hit) {  // shade_tan, shade2_tan: the geometry's tangents
      rays.tangents(s * P + p, seeds);
      gs = &seeds;
    }
    if (model == kDielectric && ry.hit) {
      if (jac == nullptr)
        shade_dielectric_ray<T>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, black, two, cr, jr);
      else
        shade_dielectric_ray<Dual<T>>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, black, two, cr, jr, gs);
    } else if (second) {  // with jac: run() takes the colours alone a tile row at a time (two_row_colours)
      shade_ray2<Dual<T>>(tex, ry.d, ry.n, ry.pos, ry.inside, prm, model, black, two, cr, jr, gs);
    } else if (gs != nullptr && !two.on && model != kSkybox) {  // shade_tan: one interface's hits
      shade_ray1_tan<Dual<T>>(tex, ry.d, ry.n, ry.inside, prm, model, black, cr, jr, gs);
    } else {  // a miss of any model (its background), or a skybox or (without gs) mirror hit: no derivative
      shade_ray(tex, ry.d, ry.n, ry.hit, ry.inside, prm, model, black, cr);
      if (jac != nullptr)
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

}  // namespace
