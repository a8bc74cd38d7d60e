// diffenv's fused CPU shading kernel (an XLA FFI custom call; docs/conventions.md).
//
// One translation unit: this file holds the FFI handlers and includes run.h, which includes, in
// order, texture.h (the cube map and its taps), ray.h (one ray's shading, values and dual numbers),
// tiles.h (a camera's rays and the vectorized tile path), pixel.h (two interfaces, the dielectric's
// chain, the per-pixel paths) and run.h itself (the threads' pass over the pixels, the normal sums).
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
// The pose targets (diffenv_shade_tan*, one interface: the normals; diffenv_shade2_tan*, two: the
// normals, hit points and sphere) carry four tangents of the geometry instead, for a fit's free
// pose (diffenv.kernel.pose_tangents).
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

#include "run.h"

namespace {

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

// The geometry's tangents with one interface (diffenv_shade_tan*): every target's inputs, then
// dnormal (4, spp, P, 3), the tangents of the given rays' outward normals in four slots. Outputs
// as shade2_tan. Any model (a skybox's colours have no normal: zero tangents).
template <ffi::DataType DT>
ffi::Error shade_tan_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> dnormal, ffi::ResultBuffer<DT> out, ffi::ResultBuffer<DT> jac,
                          DIFFENV_ATTR_PARAMS) {
  using T = ffi::NativeType<DT>;
  Inputs<DT> in{DIFFENV_IN_ARGS};
  const Attrs a = DIFFENV_ATTR_VALUES;
  Texture<T> tex{};
  Rays<T> rays{};
  int64_t n = 0;
  ffi::Error e = texture_and_rays(in, static_cast<ffi::Buffer<DT>*>(nullptr), a, tex, rays, n);
  if (e.failure()) return e;
  if (rays.camera) return ffi::Error::InvalidArgument("diffenv_shade_tan: the rays must be given");
  if (dnormal.element_count() != size_t(12 * n)) return ffi::Error::InvalidArgument("diffenv_shade_tan: dnormal must be (4, spp, P, 3)");
  rays.dN = dnormal.typed_data();  // dP stays null: one interface reads no hit point
  rays.n = n;
  return run(pool, rays, n, tex, in.params.typed_data(), in.params.element_count(), out->typed_data(), out->element_count(), jac->typed_data(),
             jac->element_count(), a, Two<T>{});
}

// The pose's tangents with two interfaces (diffenv_shade2_tan*): the shade2 target's inputs, then
// dnormal and dposition (4, spp, P, 3), the tangents of the given rays' outward normals and hit
// points in four slots, and dsphere (4, 4), the sphere's (centre, radius) tangents in those slots;
// the directions, the texture and the parameters carry none. Outputs the colours (P, 3) and in
// jac (P, 3, 6) the colours' tangents: jac[p, c, k] for slot k < 4, zero in 4 and 5. Glass,
// Fresnel and the dielectric (the models that refract); a miss's tangent is zero.
template <ffi::DataType DT>
ffi::Error shade2_tan_impl(ffi::ThreadPool pool, DIFFENV_IN(DT), ffi::Buffer<DT> position, ffi::Buffer<DT> sphere, ffi::Buffer<DT> dnormal,
                           ffi::Buffer<DT> dposition, ffi::Buffer<DT> dsphere, ffi::ResultBuffer<DT> out, ffi::ResultBuffer<DT> jac,
                           DIFFENV_ATTR_PARAMS, int64_t bounces, int64_t exit, double eps) {
  using T = ffi::NativeType<DT>;
  Two<T> two{};
  ffi::Error e = make_two(sphere, bounces, exit, eps, two);
  if (e.failure()) return e;
  if (model != kGlass && model != kFresnel && model != kDielectric)
    return ffi::Error::InvalidArgument("diffenv_shade2_tan: the model must refract (glass, fresnel or dielectric)");
  Inputs<DT> in{DIFFENV_IN_ARGS};
  const Attrs a = DIFFENV_ATTR_VALUES;
  Texture<T> tex{};
  Rays<T> rays{};
  int64_t n = 0;
  e = texture_and_rays(in, &position, a, tex, rays, n);
  if (e.failure()) return e;
  if (rays.camera) return ffi::Error::InvalidArgument("diffenv_shade2_tan: the rays must be given");
  if (dnormal.element_count() != size_t(12 * n) || dposition.element_count() != size_t(12 * n) || dsphere.element_count() != 16)
    return ffi::Error::InvalidArgument("diffenv_shade2_tan: dnormal and dposition must be (4, spp, P, 3) and dsphere (4, 4)");
  rays.dN = dnormal.typed_data();
  rays.dP = dposition.typed_data();
  rays.n = n;
  Sphere<Dual<T>> tsph{};
  const T* ds = dsphere.typed_data();
  for (int i = 0; i < 3; ++i) {
    tsph.c[i] = Dual<T>(two.sphere.c[i]);
    for (int k = 0; k < 4; ++k) tsph.c[i].d[k] = ds[4 * k + i];
  }
  tsph.r = Dual<T>(two.sphere.r);
  for (int k = 0; k < 4; ++k) tsph.r.d[k] = ds[4 * k + 3];
  tsph.t_min = Dual<T>(two.sphere.t_min);
  two.tangent_sphere = &tsph;
  return run(pool, rays, n, tex, in.params.typed_data(), in.params.element_count(), out->typed_data(), out->element_count(), jac->typed_data(),
             jac->element_count(), a, two);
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
#define DIFFENV_TAN(DT) DIFFENV_TWO(DT).Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2TanF32, shade2_tan_impl<ffi::F32>,
                              DIFFENV_ARGS(ffi::F32) DIFFENV_TAN(ffi::F32).Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  DIFFENV_TWO_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShade2TanF64, shade2_tan_impl<ffi::F64>,
                              DIFFENV_ARGS(ffi::F64) DIFFENV_TAN(ffi::F64).Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>()
                                  DIFFENV_TWO_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeTanF32, shade_tan_impl<ffi::F32>,
                              DIFFENV_ARGS(ffi::F32).Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  DIFFENV_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffenvShadeTanF64, shade_tan_impl<ffi::F64>,
                              DIFFENV_ARGS(ffi::F64).Arg<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>()
                                  DIFFENV_ATTRS);
