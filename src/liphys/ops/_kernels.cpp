// Fused CPU kernels of liphys.ops (C++/OpenMP, built by torch's cpp_extension):
//
// * the fixed-radius search, its refinement of a longer (Verlet) list, and the
//   k-nearest ball query, on cell lists;
// * ContinuousConv's per-pair geometry: each pair's relative position mapped from the
//   ball to the cube, its trilinear base cell and fractions, and the window; and its
//   backward, the analytic Jacobian (forward-mode dual numbers through the same code,
//   so the branches and one-sided kinks are the forward's own) applied to the
//   gradients of the fractions and the window, giving both point sets' gradients;
// * the contraction out[q] = sum_p sum_c w[p,c] f[j[p]] W[cell[p,c]] and its backward,
//   in blocks of queries: the per-query cell features G [B, K^3 C_in] exist for one
//   block at a time, next to one GEMM with the weights, so nothing of size N K^3 C is
//   kept between forward and backward. In float32 on AVX2 or AVX-512 the forward's GEMM
//   is this file's own (weights packed once per call, each thread scattering and
//   multiplying its block while it is in L2). For narrow outputs (C_out much below C_in)
//   it runs the other way round: H = f W per input point, then 8 corners gathered per pair.
//
// Pairs are sorted by query (row splits), so a thread owns whole output rows and needs
// no atomics; sums into input points (feature and position gradients) go to one buffer
// per thread, added at the end.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <vector>
#include <cstdint>
#include <cstring>
#include <type_traits>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

namespace {

void check(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions");
}

// ------------------------------------------------------------------ dual numbers
// A value and its derivatives with respect to the three components of a pair's relative
// position. The mapping below is written once for T and for Dual<T>.
template <class T>
struct Dual {
  T v;
  T d[3];
  Dual(T c = T(0)) : v(c), d{T(0), T(0), T(0)} {}
};
template <class T> inline T value(T x) { return x; }
template <class T> inline T value(const Dual<T>& x) { return x.v; }
template <class T> inline Dual<T> operator+(const Dual<T>& a, const Dual<T>& b) {
  Dual<T> r(a.v + b.v);
  for (int k = 0; k < 3; ++k) r.d[k] = a.d[k] + b.d[k];
  return r;
}
template <class T> inline Dual<T> operator-(const Dual<T>& a, const Dual<T>& b) {
  Dual<T> r(a.v - b.v);
  for (int k = 0; k < 3; ++k) r.d[k] = a.d[k] - b.d[k];
  return r;
}
template <class T> inline Dual<T> operator*(const Dual<T>& a, const Dual<T>& b) {
  Dual<T> r(a.v * b.v);
  for (int k = 0; k < 3; ++k) r.d[k] = a.d[k] * b.v + a.v * b.d[k];
  return r;
}
template <class T> inline Dual<T> operator/(const Dual<T>& a, const Dual<T>& b) {
  Dual<T> r(a.v / b.v);
  for (int k = 0; k < 3; ++k) r.d[k] = (a.d[k] - r.v * b.d[k]) / b.v;
  return r;
}
template <class T> inline T f_sqrt(T x) { return std::sqrt(x); }
template <class T> inline Dual<T> f_sqrt(const Dual<T>& x) {
  Dual<T> r(std::sqrt(x.v));
  const T s = T(0.5) / r.v;
  for (int k = 0; k < 3; ++k) r.d[k] = x.d[k] * s;
  return r;
}
template <class T> inline T f_atan(T x) { return std::atan(x); }
template <class T> inline Dual<T> f_atan(const Dual<T>& x) {
  Dual<T> r(std::atan(x.v));
  const T s = T(1) / (T(1) + x.v * x.v);
  for (int k = 0; k < 3; ++k) r.d[k] = x.d[k] * s;
  return r;
}
template <class T> inline T f_abs(T x) { return std::abs(x); }
template <class T> inline Dual<T> f_abs(const Dual<T>& x) {
  Dual<T> r(std::abs(x.v));
  const T s = x.v > 0 ? T(1) : (x.v < 0 ? T(-1) : T(0));  // torch's sign: 0 at 0
  for (int k = 0; k < 3; ++k) r.d[k] = x.d[k] * s;
  return r;
}
template <class T> inline T f_copysign(T a, T b) { return std::copysign(a, b); }
template <class T> inline Dual<T> f_copysign(const Dual<T>& a, const Dual<T>& b) {
  Dual<T> r(std::copysign(a.v, b.v));
  const T s = std::signbit(a.v) == std::signbit(r.v) ? T(1) : T(-1);
  for (int k = 0; k < 3; ++k) r.d[k] = a.d[k] * s;
  return r;
}
// torch's clamp_min: the gradient passes where x >= m.
template <class S, class T> inline S clamp_min(const S& x, T m) { return value(x) >= m ? x : S(m); }

// ------------------------------------------------------------ ball-to-cube mappings
// The same operations, in the same order, as cconv.ball_to_cube_volume_preserving and
// cconv.ball_to_cube_radial (the readable torch reference).
template <class S, class T>
inline void map_volume_preserving(const S p[3], S u[3]) {
  const T eps2 = T(1e-12);
  const S x = p[0], y = p[1], z = p[2];
  const S n2 = (x * x + y * y) + z * z;
  const S n = f_sqrt(clamp_min(n2, eps2));
  const S xy2 = x * x + y * y;
  S x1, y1, z1;
  if (value(S(T(1.25)) * z * z) > value(xy2)) {  // near the poles: onto the z faces
    const S s = f_sqrt(S(T(3)) * n / clamp_min(n + f_abs(z), T(1e-30)));
    x1 = x * s;
    y1 = y * s;
    z1 = f_copysign(n, z);
  } else {
    const S s = n / f_sqrt(clamp_min(xy2, eps2));
    x1 = x * s;
    y1 = y * s;
    z1 = S(T(1.5)) * z;
  }
  if (value(n2) < eps2) x1 = y1 = z1 = S(T(0));
  const S nxy2 = x1 * x1 + y1 * y1;
  const S nxy = f_sqrt(clamp_min(nxy2, eps2));
  const T four_pi = T(4.0 / M_PI);
  S x2, y2;
  if (std::abs(value(y1)) <= std::abs(value(x1))) {
    const S safe_x = std::abs(value(x1)) > 0 ? x1 : S(T(1));
    const S tx = f_copysign(nxy, x1);
    x2 = tx;
    y2 = tx * S(four_pi) * f_atan(y1 / safe_x);
  } else {
    const S safe_y = std::abs(value(y1)) > 0 ? y1 : S(T(1));
    const S ty = f_copysign(nxy, y1);
    x2 = ty * S(four_pi) * f_atan(x1 / safe_y);
    y2 = ty;
  }
  if (value(nxy2) < eps2) x2 = y2 = S(T(0));
  u[0] = S(T(0.5)) * x2;
  u[1] = S(T(0.5)) * y2;
  u[2] = S(T(0.5)) * z1;
}

template <class S, class T>
inline void map_radial(const S p[3], S u[3]) {
  int big = 0;
  for (int a = 1; a < 3; ++a)
    if (std::abs(value(p[a])) > std::abs(value(p[big]))) big = a;
  const S m = f_abs(p[big]);
  const S n = f_sqrt(clamp_min((p[0] * p[0] + p[1] * p[1]) + p[2] * p[2], T(1e-12)));
  const bool zero = value(m) < T(1e-8);
  const S mm = clamp_min(m, T(1e-8));
  for (int a = 0; a < 3; ++a) u[a] = zero ? S(T(0)) : S(T(0.5)) * p[a] * n / mm;
}

// ------------------------------------------------------------------- pair geometry
struct Geo {
  int64_t k[3];  // kernel cells along x, y, z
  double radius;
  int mapping;  // 0: volume preserving, 1: radial
  bool window, ignore_query_points;
  int64_t k3() const { return k[0] * k[1] * k[2]; }
};

template <class S, class T>
inline void map_point(const Geo& g, const S p[3], S u[3]) {
  if (g.mapping == 0)
    map_volume_preserving<S, T>(p, u);
  else
    map_radial<S, T>(p, u);
}

// One pair: its packed base cell (x | y << 8 | z << 16), fractions and window. A pair
// dropped by ignore_query_points gets window 0, which every later step skips.
template <class T>
inline void pair_geometry_one(const Geo& g, const T* xi, const T* xq, int32_t* cell, T* frac,
                              T* imp) {
  const T rel[3] = {xi[0] - xq[0], xi[1] - xq[1], xi[2] - xq[2]};
  if (g.ignore_query_points && rel[0] == 0 && rel[1] == 0 && rel[2] == 0) {
    *cell = 0;
    frac[0] = frac[1] = frac[2] = T(0);
    *imp = T(0);
    return;
  }
  const T radius = T(g.radius);
  const T p[3] = {rel[0] / radius, rel[1] / radius, rel[2] / radius};
  T u[3];
  map_point<T, T>(g, p, u);
  int32_t packed = 0;
  for (int a = 0; a < 3; ++a) {
    const T top = T(g.k[a] - 1);
    const T ga = std::min(std::max((u[a] + T(0.5)) * top, T(0)), top);
    const int64_t i0 = std::min<int64_t>((int64_t)std::floor(ga), g.k[a] - 1);
    frac[a] = std::min(std::max(ga - T(i0), T(0)), T(1));
    packed |= (int32_t)i0 << (8 * a);
  }
  *cell = packed;
  T w = T(1);
  if (g.window) {
    const T r2 = ((rel[0] * rel[0] + rel[1] * rel[1]) + rel[2] * rel[2]) / T(g.radius * g.radius);
    const T b = T(1) - r2;
    w = std::min(std::max(b * b * b, T(0)), T(1));
  }
  *imp = w;
}

// atan on [-1, 1] without branches (Cephes' atanf: one reduction, a degree-9 odd
// polynomial; about 1e-7 relative), so the float geometry loop vectorises.
inline float atan_unit(float x) {
  const float ax = std::abs(x);
  const bool big = ax > 0.41421356f;  // tan(pi / 8)
  const float y = big ? (ax - 1.0f) / (ax + 1.0f) : ax;
  const float z = y * y;
  float r = (((8.05374449538e-2f * z - 1.38776856032e-1f) * z + 1.99777106478e-1f) * z -
             3.33329491539e-1f) * z * y + y;
  r = big ? r + 0.785398163f : r;
  return std::copysign(r, x);
}

// pair_geometry_one for float and the volume-preserving mapping, branch-free (both
// sides of every choice computed, then selected), for one query's pairs at a time
// under omp simd. Same operations and order as the scalar path except atan.
template <bool WINDOW, bool IGNORE>
inline void pair_geometry_simd_t(const Geo& g, const float* xi, const float* xq, const int64_t* jp,
                                 int64_t a, int64_t b, int32_t* cell, float* frac, float* imp) {
  const float eps2 = 1e-12f, radius = (float)g.radius, r2s = (float)(g.radius * g.radius);
  const float four_pi = (float)(4.0 / M_PI);
  const float top0 = (float)(g.k[0] - 1), top1 = (float)(g.k[1] - 1), top2 = (float)(g.k[2] - 1);
  const int32_t k0 = (int32_t)g.k[0] - 1, k1 = (int32_t)g.k[1] - 1, k2 = (int32_t)g.k[2] - 1;
  const float qx = xq[0], qy = xq[1], qz = xq[2];
  // The neighbours' coordinates first (a gather), so the arithmetic below is one
  // vectorisable loop over plain float arrays.
  thread_local std::vector<float> buf;
  const int64_t n = b - a;
  buf.resize(3 * n);
  float* bx = buf.data();
  float* by = bx + n;
  float* bz = by + n;
  for (int64_t i = 0; i < n; ++i) {
    const float* y = xi + 3 * jp[a + i];
    bx[i] = y[0] - qx;
    by[i] = y[1] - qy;
    bz[i] = y[2] - qz;
  }
  cell += a;
  frac += 3 * a;
  imp += a;
  _Pragma("omp simd")
  for (int64_t p = 0; p < n; ++p) {
    const float rx = bx[p], ry = by[p], rz = bz[p];
    const bool dropped = IGNORE & (rx == 0.0f) & (ry == 0.0f) & (rz == 0.0f);
    const float x = rx / radius, yy = ry / radius, z = rz / radius;
    const float n2 = (x * x + yy * yy) + z * z;
    const float n = std::sqrt(std::max(n2, eps2));
    const float xy2 = x * x + yy * yy;
    const bool cap = 1.25f * z * z > xy2;
    const float s_cap = std::sqrt(3.0f * n / std::max(n + std::abs(z), 1e-30f));
    const float s_side = n / std::sqrt(std::max(xy2, eps2));
    const float sc = cap ? s_cap : s_side;
    const bool zero = n2 < eps2;
    const float x1 = zero ? 0.0f : x * sc;
    const float y1 = zero ? 0.0f : yy * sc;
    const float z1 = zero ? 0.0f : (cap ? std::copysign(n, z) : 1.5f * z);
    const float nxy2 = x1 * x1 + y1 * y1;
    const float nxy = std::sqrt(std::max(nxy2, eps2));
    const bool y_small = std::abs(y1) <= std::abs(x1);
    const float num = y_small ? y1 : x1, den = y_small ? x1 : y1;
    const float safe = std::abs(den) > 0.0f ? den : 1.0f;
    const float t = std::copysign(nxy, den);
    const float an = t * four_pi * atan_unit(num / safe);
    const bool flat = nxy2 < eps2;
    const float x2 = flat ? 0.0f : (y_small ? t : an);
    const float y2 = flat ? 0.0f : (y_small ? an : t);
    const float u0 = 0.5f * x2, u1 = 0.5f * y2, u2 = 0.5f * z1;
    const float g0 = std::min(std::max((u0 + 0.5f) * top0, 0.0f), top0);
    const float g1 = std::min(std::max((u1 + 0.5f) * top1, 0.0f), top1);
    const float g2 = std::min(std::max((u2 + 0.5f) * top2, 0.0f), top2);
    const int32_t i0 = std::min((int32_t)std::floor(g0), k0);
    const int32_t i1 = std::min((int32_t)std::floor(g1), k1);
    const int32_t i2 = std::min((int32_t)std::floor(g2), k2);
    const float bw = 1.0f - ((rx * rx + ry * ry) + rz * rz) / r2s;
    const float w = WINDOW ? std::min(std::max(bw * bw * bw, 0.0f), 1.0f) : 1.0f;
    cell[p] = dropped ? 0 : (i0 | (i1 << 8) | (i2 << 16));
    frac[3 * p] = dropped ? 0.0f : std::min(std::max(g0 - (float)i0, 0.0f), 1.0f);
    frac[3 * p + 1] = dropped ? 0.0f : std::min(std::max(g1 - (float)i1, 0.0f), 1.0f);
    frac[3 * p + 2] = dropped ? 0.0f : std::min(std::max(g2 - (float)i2, 0.0f), 1.0f);
    imp[p] = dropped ? 0.0f : w;
  }
}

inline void pair_geometry_simd(const Geo& g, const float* xi, const float* xq, const int64_t* jp,
                               int64_t a, int64_t b, int32_t* cell, float* frac, float* imp) {
  // Window and ignore as template constants: loop-invariant selects kept GCC from
  // vectorising the loop.
  if (g.window) {
    if (g.ignore_query_points)
      pair_geometry_simd_t<true, true>(g, xi, xq, jp, a, b, cell, frac, imp);
    else
      pair_geometry_simd_t<true, false>(g, xi, xq, jp, a, b, cell, frac, imp);
  } else if (g.ignore_query_points) {
    pair_geometry_simd_t<false, true>(g, xi, xq, jp, a, b, cell, frac, imp);
  } else {
    pair_geometry_simd_t<false, false>(g, xi, xq, jp, a, b, cell, frac, imp);
  }
}

// All pairs through pair_geometry_simd: float32 only (false: use the scalar path).
template <class T>
inline bool pair_geometry_all_simd(const Geo&, const T*, const T*, const int64_t*, const int64_t*,
                                   int64_t, int32_t*, T*, T*) {
  return false;
}
template <>
inline bool pair_geometry_all_simd<float>(const Geo& g, const float* xi, const float* xq,
                                          const int64_t* jp, const int64_t* sp, int64_t n_out,
                                          int32_t* cp, float* fp, float* ip) {
  _Pragma("omp parallel for schedule(dynamic, 64)")
  for (int64_t q = 0; q < n_out; ++q)
    pair_geometry_simd(g, xi, xq + 3 * q, jp, sp[q], sp[q + 1], cp, fp, ip);
  return true;
}

// The gradient of one pair's relative position from those of its fractions and window.
template <class T>
inline void pair_geometry_grad_one(const Geo& g, const T* xi, const T* xq, const T* gfrac, T gimp,
                                   T grel[3]) {
  grel[0] = grel[1] = grel[2] = T(0);
  const T rel[3] = {xi[0] - xq[0], xi[1] - xq[1], xi[2] - xq[2]};
  if (g.ignore_query_points && rel[0] == 0 && rel[1] == 0 && rel[2] == 0) return;
  const T radius = T(g.radius);
  Dual<T> p[3];
  for (int a = 0; a < 3; ++a) {
    p[a] = Dual<T>(rel[a] / radius);
    p[a].d[a] = T(1) / radius;
  }
  Dual<T> u[3];
  map_point<Dual<T>, T>(g, p, u);
  for (int a = 0; a < 3; ++a) {
    const T top = T(g.k[a] - 1);
    const T ga = (u[a].v + T(0.5)) * top;
    if (!(ga >= T(0) && ga <= top)) continue;  // clamped: no gradient (torch: inclusive)
    for (int b = 0; b < 3; ++b) grel[b] += gfrac[a] * top * u[a].d[b];
  }
  if (g.window) {
    const T r2s = T(g.radius * g.radius);
    const T b = T(1) - ((rel[0] * rel[0] + rel[1] * rel[1]) + rel[2] * rel[2]) / r2s;
    const T w = b * b * b;
    if (w >= T(0) && w <= T(1))
      for (int a = 0; a < 3; ++a) grel[a] += gimp * T(3) * b * b * (T(-2) * rel[a] / r2s);
  }
}

// A pair's packed base cell (x | y << 8 | z << 16, as pair_geometry writes it) as cell
// coordinates, and cell coordinates as the kernel's flat cell index.
inline std::array<int64_t, 3> unpack_cell(int32_t packed) {
  return {packed & 255, (packed >> 8) & 255, (packed >> 16) & 255};
}
inline int64_t flat_cell(const Geo& g, int64_t ix, int64_t iy, int64_t iz) {
  return (iz * g.k[1] + iy) * g.k[0] + ix;
}

// The 8 corners of a pair: cells and weights (trilinear x window), and the trilinear
// factors per axis for the backward.
template <class T>
struct Corners {
  int64_t cell[8];
  T w[8];
  T f[3][2];  // f[axis][corner side]: 1 - a, a
};

template <class T>
inline void corners(const Geo& g, int32_t packed, const T* a, T imp, Corners<T>& c) {
  const auto [ix, iy, iz] = unpack_cell(packed);
  const int64_t kx = g.k[0], ky = g.k[1], kz = g.k[2];
  const int64_t base = flat_cell(g, ix, iy, iz);
  const int64_t sx = ix < kx - 1 ? 1 : 0, sy = iy < ky - 1 ? kx : 0;
  const int64_t sz = iz < kz - 1 ? kx * ky : 0;
  for (int d = 0; d < 3; ++d) {
    c.f[d][0] = T(1) - a[d];
    c.f[d][1] = a[d];
  }
  for (int cz = 0; cz < 2; ++cz)
    for (int cy = 0; cy < 2; ++cy)
      for (int cx = 0; cx < 2; ++cx) {
        const int k = (cz * 2 + cy) * 2 + cx;
        c.cell[k] = base + cx * sx + cy * sy + cz * sz;
        c.w[k] = c.f[0][cx] * c.f[1][cy] * c.f[2][cz] * imp;
      }
}

// G rows of one query: G[cell_k, :] += w_k f_j for the 8 corners, one pass over the
// channels (each feature loaded once; corners at the kernel's upper edge may share a
// cell, which the in-order updates of one channel handle).
template <class T>
inline void add_corners(const Corners<T>& c, const T* __restrict fj, int64_t n, T* G) {
  T* d0 = G + c.cell[0] * n; T* d1 = G + c.cell[1] * n;
  T* d2 = G + c.cell[2] * n; T* d3 = G + c.cell[3] * n;
  T* d4 = G + c.cell[4] * n; T* d5 = G + c.cell[5] * n;
  T* d6 = G + c.cell[6] * n; T* d7 = G + c.cell[7] * n;
  const T w0 = c.w[0], w1 = c.w[1], w2 = c.w[2], w3 = c.w[3];
  const T w4 = c.w[4], w5 = c.w[5], w6 = c.w[6], w7 = c.w[7];
  _Pragma("omp simd")
  for (int64_t ch = 0; ch < n; ++ch) {
    const T v = fj[ch];
    d0[ch] += w0 * v; d1[ch] += w1 * v; d2[ch] += w2 * v; d3[ch] += w3 * v;
    d4[ch] += w4 * v; d5[ch] += w5 * v; d6[ch] += w6 * v; d7[ch] += w7 * v;
  }
}

// The backward of add_corners for one pair: gw_k = <dG[cell_k], f_j> (when gw) and
// g_j += sum_k w_k dG[cell_k] (when gj).
template <class T>
inline void corner_backward(const Corners<T>& c, const T* __restrict fj, int64_t n, const T* dG,
                            T* gw, T* __restrict gj) {
  const T* s0 = dG + c.cell[0] * n; const T* s1 = dG + c.cell[1] * n;
  const T* s2 = dG + c.cell[2] * n; const T* s3 = dG + c.cell[3] * n;
  const T* s4 = dG + c.cell[4] * n; const T* s5 = dG + c.cell[5] * n;
  const T* s6 = dG + c.cell[6] * n; const T* s7 = dG + c.cell[7] * n;
  if (gw) {
    T a0 = 0, a1 = 0, a2 = 0, a3 = 0, a4 = 0, a5 = 0, a6 = 0, a7 = 0;
    _Pragma("omp simd reduction(+ : a0, a1, a2, a3, a4, a5, a6, a7)")
    for (int64_t ch = 0; ch < n; ++ch) {
      const T v = fj[ch];
      a0 += s0[ch] * v; a1 += s1[ch] * v; a2 += s2[ch] * v; a3 += s3[ch] * v;
      a4 += s4[ch] * v; a5 += s5[ch] * v; a6 += s6[ch] * v; a7 += s7[ch] * v;
    }
    gw[0] = a0; gw[1] = a1; gw[2] = a2; gw[3] = a3;
    gw[4] = a4; gw[5] = a5; gw[6] = a6; gw[7] = a7;
  }
  if (gj) {
    const T w0 = c.w[0], w1 = c.w[1], w2 = c.w[2], w3 = c.w[3];
    const T w4 = c.w[4], w5 = c.w[5], w6 = c.w[6], w7 = c.w[7];
    _Pragma("omp simd")
    for (int64_t ch = 0; ch < n; ++ch)
      gj[ch] += ((w0 * s0[ch] + w1 * s1[ch]) + (w2 * s2[ch] + w3 * s3[ch])) +
                ((w4 * s4[ch] + w5 * s5[ch]) + (w6 * s6[ch] + w7 * s7[ch]));
  }
}

// Gradients of a pair's fractions and window from those of its 8 corner weights.
template <class T>
inline void corner_grads(const Corners<T>& c, const T gw[8], T imp, T* gfrac, T* gimp) {
  T gx = 0, gy = 0, gz = 0, gi = 0;
  for (int cz = 0; cz < 2; ++cz)
    for (int cy = 0; cy < 2; ++cy)
      for (int cx = 0; cx < 2; ++cx) {
        const T v = gw[(cz * 2 + cy) * 2 + cx];
        const T fx = c.f[0][cx], fy = c.f[1][cy], fz = c.f[2][cz];
        gx += v * (cx ? T(1) : T(-1)) * fy * fz;
        gy += v * fx * (cy ? T(1) : T(-1)) * fz;
        gz += v * fx * fy * (cz ? T(1) : T(-1));
        gi += v * fx * fy * fz;
      }
  gfrac[0] = gx * imp;
  gfrac[1] = gy * imp;
  gfrac[2] = gz * imp;
  *gimp = gi;
}

Geo make_geo(std::vector<int64_t> k, double radius, int64_t mapping, bool window, bool ignore) {
  TORCH_CHECK(k.size() == 3, "kernel size must have 3 entries");
  for (int a = 0; a < 3; ++a) TORCH_CHECK(k[a] >= 1 && k[a] <= 255, "kernel size must be 1..255");
  Geo g;
  for (int a = 0; a < 3; ++a) g.k[a] = k[a];
  g.radius = radius;
  g.mapping = (int)mapping;
  g.window = window;
  g.ignore_query_points = ignore;
  return g;
}

int64_t block_rows(int64_t row_floats, int64_t budget = 1 << 18) {
  return std::max<int64_t>(8, budget / std::max<int64_t>(row_floats, 1));
}

// What the contraction reads: features [N_in, C_in] and, per pair (sorted by query),
// its packed base cell, fractions, window and input point.
template <class T>
struct Pairs {
  const T* f;
  int64_t c_in;
  const int32_t* cell;
  const T* frac;
  const T* imp;
  const int64_t* j;
  const int64_t* sp;

  Pairs(const torch::Tensor& f_, const torch::Tensor& cell_, const torch::Tensor& frac_,
        const torch::Tensor& imp_, const torch::Tensor& j_, const torch::Tensor& splits_)
      : f(f_.data_ptr<T>()), c_in(f_.size(1)), cell(cell_.data_ptr<int32_t>()),
        frac(frac_.data_ptr<T>()), imp(imp_.data_ptr<T>()), j(j_.data_ptr<int64_t>()),
        sp(splits_.data_ptr<int64_t>()) {}

  // fn(p, corners) for each pair p of query q that carries weight (window > 0).
  template <class F>
  void each(const Geo& g, int64_t q, F&& fn) const {
    Corners<T> c;
    for (int64_t p = sp[q]; p < sp[q + 1]; ++p) {
      if (imp[p] == T(0)) continue;
      corners(g, cell[p], frac + 3 * p, imp[p], c);
      fn(p, c);
    }
  }
};

// One query's row of the scatter: G[cell, :] = sum of w f[j] over its pairs' corners.
// (Bucketing each query's corners by cell, to write every row once, was slower: it
// reads each f[j] 8 times.)
template <class T>
inline void scatter_row(const Geo& g, const Pairs<T>& P, int64_t q, T* gq) {
  std::fill(gq, gq + g.k3() * P.c_in, T(0));
  P.each(g, q, [&](int64_t p, const Corners<T>& c) {
    add_corners(c, P.f + P.j[p] * P.c_in, P.c_in, gq);
  });
}

// G rows [s, e) of the scatter, the queries shared among the threads.
template <class T>
void scatter_block(const Geo& g, const Pairs<T>& P, int64_t s, int64_t e, T* G) {
  const int64_t row = g.k3() * P.c_in;
  _Pragma("omp parallel for schedule(dynamic, 4)")
  for (int64_t q = s; q < e; ++q) scatter_row(g, P, q, G + (q - s) * row);
}

// ---------------------------------------------------------------------- packed GEMM
// C [M, N] = A [M, K] (rows lda apart) times W [K, N], float32, on AVX2 + FMA or
// AVX-512: W packed once per layer call into panels of PW columns ([N/PW][K][PW]), A read
// in place (a block's cell features, just scattered), an R x PW register tile, K in
// chunks of KC so that a panel's chunk stays in L1. Called per block of queries, a
// library GEMM re-packs the whole weight matrix every block: on a Zen 3 core that was a
// sixth of the layer's time, and its kernel ran at about half of the FMA peak.
//
// AVX2: 16-column panels (two ymm a row), 6-row tiles. AVX-512 (N a multiple of 32):
// 32-column panels (two zmm a row), 12-row tiles, twice the work per instruction. Every
// output element is summed over k in the same order, one FMA a term, whatever the tile,
// so both give the same bits (tested).
#if defined(__AVX2__) && defined(__FMA__)
constexpr bool kPackedGemm = true;

void pack_panels(const float* w, int64_t K, int64_t N, int64_t pw, float* out) {
  for (int64_t np = 0; np < N / pw; ++np)
    for (int64_t k = 0; k < K; ++k)
      std::copy(w + k * N + np * pw, w + k * N + np * pw + pw, out + (np * K + k) * pw);
}

template <int R>
inline void tile16(const float* A, int64_t lda, const float* B, int64_t kc, float* C,
                   int64_t ldc, bool first) {
  __m256 c0[R], c1[R];
  for (int r = 0; r < R; ++r) {
    c0[r] = first ? _mm256_setzero_ps() : _mm256_loadu_ps(C + r * ldc);
    c1[r] = first ? _mm256_setzero_ps() : _mm256_loadu_ps(C + r * ldc + 8);
  }
  for (int64_t k = 0; k < kc; ++k) {
    const __m256 b0 = _mm256_load_ps(B + 16 * k), b1 = _mm256_load_ps(B + 16 * k + 8);
    for (int r = 0; r < R; ++r) {
      const __m256 a = _mm256_broadcast_ss(A + r * lda + k);
      c0[r] = _mm256_fmadd_ps(a, b0, c0[r]);
      c1[r] = _mm256_fmadd_ps(a, b1, c1[r]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm256_storeu_ps(C + r * ldc, c0[r]);
    _mm256_storeu_ps(C + r * ldc + 8, c1[r]);
  }
}

#if defined(__AVX512F__)
constexpr bool kWideTile = true;

template <int R>
inline void tile32(const float* A, int64_t lda, const float* B, int64_t kc, float* C,
                   int64_t ldc, bool first) {
  __m512 c0[R], c1[R];
  for (int r = 0; r < R; ++r) {
    c0[r] = first ? _mm512_setzero_ps() : _mm512_loadu_ps(C + r * ldc);
    c1[r] = first ? _mm512_setzero_ps() : _mm512_loadu_ps(C + r * ldc + 16);
  }
  for (int64_t k = 0; k < kc; ++k) {
    const __m512 b0 = _mm512_load_ps(B + 32 * k), b1 = _mm512_load_ps(B + 32 * k + 16);
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * lda + k]);
      c0[r] = _mm512_fmadd_ps(a, b0, c0[r]);
      c1[r] = _mm512_fmadd_ps(a, b1, c1[r]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(C + r * ldc, c0[r]);
    _mm512_storeu_ps(C + r * ldc + 16, c1[r]);
  }
}
#else
constexpr bool kWideTile = false;
template <int R>
inline void tile32(const float*, int64_t, const float*, int64_t, float*, int64_t, bool) {}
#endif

constexpr int64_t KC = 256;

// fn(std::integral_constant<int, r>) for a runtime r in [1, R]: a tile template of r
// rows for the last, partial tile of a block.
template <int R, class F>
inline void with_rows(int64_t r, F&& fn) {
  if constexpr (R > 1) {
    if (r < R) return with_rows<R - 1>(r, fn);
  }
  fn(std::integral_constant<int, R>{});
}

// Whether a float32 GEMM with N columns takes the 32-column AVX-512 tile (set_wide_tile:
// tests compare it with the 16-column one).
bool wide_tile = true;
inline int64_t panel_width(int64_t N) { return kWideTile && wide_tile && N % 32 == 0 ? 32 : 16; }
// The tile's rows: a block of queries is a whole number of them.
inline int64_t tile_rows(int64_t N) { return panel_width(N) == 32 ? 12 : 6; }

// One panel's chunk [k0, k0 + kc) for all M rows, in tiles of tile_rows rows.
template <int PW>
inline void panel_rows(const float* A, int64_t M, int64_t lda, const float* B, int64_t kc,
                       float* C, int64_t ldc, bool first) {
  constexpr int TR = PW == 32 ? 12 : 6;
  for (int64_t m0 = 0; m0 < M; m0 += TR) {
    const float* a = A + m0 * lda;
    float* c = C + m0 * ldc;
    with_rows<TR>(std::min<int64_t>(TR, M - m0), [&](auto r) {
      if constexpr (PW == 32)
        tile32<decltype(r)::value>(a, lda, B, kc, c, ldc, first);
      else
        tile16<decltype(r)::value>(a, lda, B, kc, c, ldc, first);
    });
  }
}

// K chunk outermost: a chunk of the block's rows serves every panel from L1.
void gemm_packed(const float* A, int64_t M, int64_t K, int64_t lda, const float* Wp, int64_t N,
                 float* C) {
  const int64_t pw = panel_width(N);
  for (int64_t k0 = 0; k0 < K; k0 += KC)
    for (int64_t np = 0; np < N / pw; ++np) {
      const float* B = Wp + (np * K + k0) * pw;
      const int64_t kc = std::min(KC, K - k0);
      if (pw == 32)
        panel_rows<32>(A + k0, M, lda, B, kc, C + np * pw, N, k0 == 0);
      else
        panel_rows<16>(A + k0, M, lda, B, kc, C + np * pw, N, k0 == 0);
    }
}

#else
constexpr bool kPackedGemm = false;
constexpr bool kWideTile = false;
bool wide_tile = false;
inline int64_t panel_width(int64_t) { return 16; }
inline int64_t tile_rows(int64_t) { return 6; }
void pack_panels(const float*, int64_t, int64_t, int64_t, float*) {}
void gemm_packed(const float*, int64_t, int64_t, int64_t, const float*, int64_t, float*) {}
#endif

// W [K, N] packed into 64-byte aligned panels held by `store`.
const float* packed_panels(const float* w, int64_t K, int64_t N, std::vector<float>& store) {
  store.resize(K * N + 16);
  float* wp = store.data();
  wp += (16 - ((uintptr_t)wp / sizeof(float)) % 16) % 16;
  pack_panels(w, K, N, panel_width(N), wp);
  return wp;
}

// ------------------------------------------------------------ bfloat16 GEMM
// The same 12 x 32 tile with bfloat16 inputs and float32 sums (AVX512_BF16's VDPBF16PS,
// two products a lane an instruction: twice the float32 tile's rate). Each input is
// rounded to bfloat16 (8 bits of mantissa) first, so the result differs from float32's
// by about 2^-9 of the terms' size: for rollouts without a gradient, asked for
// (set_gemm_bf16), never for training. W is packed as [N/32][K/2][32][2]: the two
// rows k, k + 1 of each column side by side; a block's cell features are rounded row by
// row after the scatter, and each 32-bit broadcast carries the pair A[r][k], A[r][k + 1].
#if defined(__AVX512BF16__) && defined(__AVX512F__)
constexpr bool kBf16Tile = true;

inline uint16_t to_bf16(float f) {  // round to nearest even (finite inputs)
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return uint16_t((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
}

void pack_panels_bf16(const float* w, int64_t K, int64_t N, uint16_t* out) {
  for (int64_t np = 0; np < N / 32; ++np)
    for (int64_t kp = 0; kp < K / 2; ++kp)
      for (int64_t c = 0; c < 32; ++c)
        for (int64_t t = 0; t < 2; ++t)
          out[((np * (K / 2) + kp) * 32 + c) * 2 + t] = to_bf16(w[(2 * kp + t) * N + np * 32 + c]);
}

template <int R>
inline void tile32_bf16(const uint16_t* A, int64_t lda, const uint16_t* B, int64_t kc, float* C,
                        int64_t ldc, bool first) {
  __m512 c0[R], c1[R];
  for (int r = 0; r < R; ++r) {
    c0[r] = first ? _mm512_setzero_ps() : _mm512_loadu_ps(C + r * ldc);
    c1[r] = first ? _mm512_setzero_ps() : _mm512_loadu_ps(C + r * ldc + 16);
  }
  for (int64_t k = 0; k < kc; k += 2) {
    const __m512bh b0 = (__m512bh)_mm512_load_si512(B + 32 * k);
    const __m512bh b1 = (__m512bh)_mm512_load_si512(B + 32 * k + 32);
    for (int r = 0; r < R; ++r) {
      int32_t pair;
      std::memcpy(&pair, A + r * lda + k, 4);
      const __m512bh a = (__m512bh)_mm512_set1_epi32(pair);
      c0[r] = _mm512_dpbf16_ps(c0[r], a, b0);
      c1[r] = _mm512_dpbf16_ps(c1[r], a, b1);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(C + r * ldc, c0[r]);
    _mm512_storeu_ps(C + r * ldc + 16, c1[r]);
  }
}

void gemm_packed_bf16(const uint16_t* A, int64_t M, int64_t K, const uint16_t* Wp, int64_t N,
                      float* C) {
  for (int64_t k0 = 0; k0 < K; k0 += KC)
    for (int64_t np = 0; np < N / 32; ++np) {
      const uint16_t* B = Wp + (np * K + k0) * 32;
      const int64_t kc = std::min(KC, K - k0);
      float* c = C + np * 32;
      for (int64_t m0 = 0; m0 < M; m0 += 12) {
        const uint16_t* a = A + m0 * K + k0;
        float* cm = c + m0 * N;
        with_rows<12>(std::min<int64_t>(12, M - m0), [&](auto r) {
          tile32_bf16<decltype(r)::value>(a, K, B, kc, cm, N, k0 == 0);
        });
      }
    }
}
#else
constexpr bool kBf16Tile = false;
inline uint16_t to_bf16(float) { return 0; }
void pack_panels_bf16(const float*, int64_t, int64_t, uint16_t*) {}
void gemm_packed_bf16(const uint16_t*, int64_t, int64_t, const uint16_t*, int64_t, float*) {}
#endif

// Whether float32 forward contractions with C_out a multiple of 32 and an even K round
// to bfloat16 for the GEMM (set_gemm_bf16; Python asks for it in rollouts only).
bool gemm_bf16 = false;

// The forward contraction, float32 with the packed GEMM: each thread scatters a block
// of `rows` queries into its own buffer and multiplies it at once, while it is in L2.
void contract_packed(const Geo& g, const Pairs<float>& P, const float* w, int64_t c_out,
                     int64_t n_out, float* out) {
  const int64_t K = g.k3() * P.c_in;
  // About 512 KiB of cell features a block (the L2 of a Zen 3 core), whole tiles.
  const int64_t tr = tile_rows(c_out);
  const int64_t rows =
      std::min<int64_t>(48, std::max<int64_t>(tr, ((1 << 17) / K + tr / 2) / tr * tr));
  const bool bf16 = kBf16Tile && gemm_bf16 && c_out % 32 == 0 && K % 2 == 0;
  std::vector<float> packed;
  std::vector<uint16_t> packed_bf16;
  const float* wp = nullptr;
  const uint16_t* wb = nullptr;
  if (bf16) {
    packed_bf16.resize(K * c_out + 32);
    uint16_t* a = packed_bf16.data();
    a += (32 - ((uintptr_t)a / sizeof(uint16_t)) % 32) % 32;  // 64-byte aligned
    pack_panels_bf16(w, K, c_out, a);
    wb = a;
  } else {
    wp = packed_panels(w, K, c_out, packed);
  }
  const int64_t nblk = (n_out + rows - 1) / rows;
  _Pragma("omp parallel")
  {
    std::vector<float> G(rows * K);
    std::vector<uint16_t> Gb(bf16 ? rows * K : 0);
    _Pragma("omp for schedule(dynamic, 1)")
    for (int64_t b = 0; b < nblk; ++b) {
      const int64_t s = b * rows, e = std::min(n_out, s + rows);
      for (int64_t q = s; q < e; ++q) scatter_row(g, P, q, G.data() + (q - s) * K);
      if (bf16) {
        const int64_t m = (e - s) * K;
        _Pragma("omp simd")
        for (int64_t k = 0; k < m; ++k) Gb[k] = to_bf16(G[k]);
        gemm_packed_bf16(Gb.data(), e - s, K, wb, c_out, out + s * c_out);
      } else {
        gemm_packed(G.data(), e - s, K, K, wp, c_out, out + s * c_out);
      }
    }
  }
}

// Whether float32 forward contractions take contract_packed (set_packed_gemm: tests
// compare it with the library GEMM). The backward keeps the library's: for its dG =
// grad W^T (a short K, a wide N) this tiling was slower (780 vs 681 ms at 10k/96/64).
bool packed_gemm = true;

// contract_packed where it applies (float32, C_out a multiple of 16); false otherwise.
template <class T>
bool contract_packed_if(const Geo&, const Pairs<T>&, const torch::Tensor&, torch::Tensor&) {
  return false;
}
template <>
bool contract_packed_if<float>(const Geo& g, const Pairs<float>& P, const torch::Tensor& w,
                               torch::Tensor& out) {
  const int64_t c_out = w.size(1);
  if (!(kPackedGemm && packed_gemm && c_out % 16 == 0)) return false;
  contract_packed(g, P, w.data_ptr<float>(), c_out, out.size(0), out.data_ptr<float>());
  return true;
}

// The gather form's second half: out[q] = sum over q's pairs and corners of w H[j, cell]
// (H = f W per input point, [N_in, K3, C_out]). C: C_out when known at compile time
// (the sums stay in registers), 0 for any. The H rows are far apart in memory and the
// corners pick a few lines of each, so the lines of the pair PREFETCH ahead are asked
// for early: without that the loop waits on memory.
template <class T, int C>
void gather_rows_t(const Geo& g, const Pairs<T>& P, const T* hp, int64_t c_out, int64_t n_out,
                   T* op) {
  constexpr int64_t PREFETCH = 6;
  const int64_t k3 = g.k3(), nc = C ? C : c_out, m = P.sp[n_out];
  const int64_t kx = g.k[0], kxy = g.k[0] * g.k[1];
  _Pragma("omp parallel for schedule(dynamic, 16)")
  for (int64_t q = 0; q < n_out; ++q) {
    T acc[C ? C : 1];
    T* oq = op + q * nc;
    T* a = C ? acc : oq;
    for (int64_t ch = 0; ch < nc; ++ch) a[ch] = T(0);
    P.each(g, q, [&](int64_t p, const Corners<T>& c) {
      const int64_t ahead = p + PREFETCH;
      if (ahead < m) {
        const auto [ix, iy, iz] = unpack_cell(P.cell[ahead]);
        const T* hn = hp + (P.j[ahead] * k3 + flat_cell(g, ix, iy, iz)) * nc;
        __builtin_prefetch(hn);
        __builtin_prefetch(hn + kx * nc);
        __builtin_prefetch(hn + kxy * nc);
        __builtin_prefetch(hn + (kx + kxy) * nc);
      }
      const T* hj = hp + P.j[p] * k3 * nc;
      for (int kk = 0; kk < 8; ++kk) {
        const T wk = c.w[kk];
        const T* src = hj + c.cell[kk] * nc;
        for (int64_t ch = 0; ch < nc; ++ch) a[ch] += wk * src[ch];
      }
    });
    if (C)
      for (int64_t ch = 0; ch < nc; ++ch) oq[ch] = acc[ch];
  }
}

template <class T>
void gather_rows(const Geo& g, const Pairs<T>& P, const T* hp, int64_t c_out, int64_t n_out,
                 T* op) {
  switch (c_out) {
    case 1: return gather_rows_t<T, 1>(g, P, hp, c_out, n_out, op);
    case 2: return gather_rows_t<T, 2>(g, P, hp, c_out, n_out, op);
    case 3: return gather_rows_t<T, 3>(g, P, hp, c_out, n_out, op);
    case 4: return gather_rows_t<T, 4>(g, P, hp, c_out, n_out, op);
    case 8: return gather_rows_t<T, 8>(g, P, hp, c_out, n_out, op);
    case 16: return gather_rows_t<T, 16>(g, P, hp, c_out, n_out, op);
    default: return gather_rows_t<T, 0>(g, P, hp, c_out, n_out, op);
  }
}

torch::Tensor weights_by_input(const torch::Tensor& w, int64_t k3, int64_t c_in, int64_t c_out) {
  // [K3 * C_in, C_out] -> [C_in, K3 * C_out], for the gather form.
  return w.view({k3, c_in, c_out}).permute({1, 0, 2}).reshape({c_in, k3 * c_out}).contiguous();
}

}  // namespace

// Whether float32 geometry takes the vectorised path (set_simd_geometry: tests compare
// the two).
bool simd_geometry = true;
void set_simd_geometry(bool on) { simd_geometry = on; }
void set_packed_gemm(bool on) { packed_gemm = on; }
void set_wide_tile(bool on) { wide_tile = on; }
void set_gemm_bf16(bool on) { gemm_bf16 = on; }
bool has_bf16_tile() { return kBf16Tile; }
bool has_wide_tile() { return kWideTile; }

std::vector<torch::Tensor> pair_geometry(torch::Tensor inp, torch::Tensor outp, torch::Tensor j,
                                         torch::Tensor splits, std::vector<int64_t> k,
                                         double radius, int64_t mapping, bool window,
                                         bool ignore) {
  check(inp, "inp_positions", 2); check(outp, "out_positions", 2);
  check(j, "point_index", 1); check(splits, "row_splits", 1);
  TORCH_CHECK(inp.scalar_type() == outp.scalar_type(), "positions differ in dtype");
  const Geo g = make_geo(k, radius, mapping, window, ignore);
  const int64_t m = j.size(0), n_out = splits.size(0) - 1;
  auto cell = torch::empty({m}, torch::kInt);
  auto frac = torch::empty({m, 3}, inp.options());
  auto imp = torch::empty({m}, inp.options());
  AT_DISPATCH_FLOATING_TYPES(inp.scalar_type(), "pair_geometry", [&] {
    const scalar_t* xi = inp.data_ptr<scalar_t>();
    const scalar_t* xq = outp.data_ptr<scalar_t>();
    const int64_t* jp = j.data_ptr<int64_t>();
    const int64_t* sp = splits.data_ptr<int64_t>();
    int32_t* cp = cell.data_ptr<int32_t>();
    scalar_t* fp = frac.data_ptr<scalar_t>();
    scalar_t* ip = imp.data_ptr<scalar_t>();
    if (g.mapping == 0 && simd_geometry &&
        pair_geometry_all_simd(g, xi, xq, jp, sp, n_out, cp, fp, ip))
      return;
_Pragma("omp parallel for schedule(dynamic, 64)")
    for (int64_t q = 0; q < n_out; ++q)
      for (int64_t p = sp[q]; p < sp[q + 1]; ++p)
        pair_geometry_one(g, xi + 3 * jp[p], xq + 3 * q, cp + p, fp + 3 * p, ip + p);
  });
  return {cell, frac, imp};
}

std::vector<torch::Tensor> pair_geometry_backward(torch::Tensor gfrac, torch::Tensor gimp,
                                                  torch::Tensor inp, torch::Tensor outp,
                                                  torch::Tensor j, torch::Tensor splits,
                                                  std::vector<int64_t> k, double radius,
                                                  int64_t mapping, bool window, bool ignore) {
  check(gfrac, "grad_frac", 2); check(gimp, "grad_imp", 1);
  const Geo g = make_geo(k, radius, mapping, window, ignore);
  const int64_t n_in = inp.size(0), n_out = splits.size(0) - 1;
  const int nt = omp_get_max_threads();
  auto g_out = torch::zeros_like(outp);
  auto g_in = torch::zeros({nt, n_in, 3}, inp.options());
  AT_DISPATCH_FLOATING_TYPES(inp.scalar_type(), "pair_geometry_backward", [&] {
    const scalar_t* xi = inp.data_ptr<scalar_t>();
    const scalar_t* xq = outp.data_ptr<scalar_t>();
    const int64_t* jp = j.data_ptr<int64_t>();
    const int64_t* sp = splits.data_ptr<int64_t>();
    const scalar_t* gf = gfrac.data_ptr<scalar_t>();
    const scalar_t* gi = gimp.data_ptr<scalar_t>();
    scalar_t* go = g_out.data_ptr<scalar_t>();
    scalar_t* gin = g_in.data_ptr<scalar_t>();
_Pragma("omp parallel")
    {
      scalar_t* mine = gin + (int64_t)omp_get_thread_num() * n_in * 3;
      // Static: each thread sums the same pairs in the same order every run.
_Pragma("omp for schedule(static)")
      for (int64_t q = 0; q < n_out; ++q)
        for (int64_t p = sp[q]; p < sp[q + 1]; ++p) {
          scalar_t grel[3];
          pair_geometry_grad_one(g, xi + 3 * jp[p], xq + 3 * q, gf + 3 * p, gi[p], grel);
          for (int a = 0; a < 3; ++a) {
            mine[3 * jp[p] + a] += grel[a];
            go[3 * q + a] -= grel[a];
          }
        }
    }
  });
  return {g_in.sum(0), g_out};
}

// out [N_out, C_out] = sum over pairs and corners of w f[j] W[cell] (no bias).
torch::Tensor cconv_forward(torch::Tensor f, torch::Tensor w, torch::Tensor cell,
                            torch::Tensor frac, torch::Tensor imp, torch::Tensor j,
                            torch::Tensor splits, std::vector<int64_t> k, bool gather) {
  check(f, "features", 2); check(w, "weights", 2); check(cell, "cells", 1);
  check(frac, "fractions", 2); check(imp, "window", 1); check(j, "point_index", 1);
  check(splits, "row_splits", 1);
  const Geo g = make_geo(k, 1.0, 0, true, false);
  const int64_t k3 = g.k3(), c_in = f.size(1), c_out = w.size(1), n_out = splits.size(0) - 1;
  TORCH_CHECK(w.size(0) == k3 * c_in, "weights must be [K^3 C_in, C_out]");
  auto out = torch::empty({n_out, c_out}, f.options());
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "cconv_forward", [&] {
    const Pairs<scalar_t> P(f, cell, frac, imp, j, splits);
    if (gather) {
      const auto h = torch::mm(f, weights_by_input(w, k3, c_in, c_out));  // [N_in, K3 C_out]
      gather_rows(g, P, h.data_ptr<scalar_t>(), c_out, n_out, out.data_ptr<scalar_t>());
      return;
    }
    if (contract_packed_if(g, P, w, out)) return;
    const int64_t rows = block_rows(k3 * c_in);
    auto G = torch::empty({std::min(rows, std::max<int64_t>(n_out, 1)), k3 * c_in}, f.options());
    for (int64_t s = 0; s < n_out; s += rows) {
      const int64_t e = std::min(n_out, s + rows);
      scatter_block(g, P, s, e, G.data_ptr<scalar_t>());
      auto o = out.narrow(0, s, e - s);
      torch::mm_out(o, G.narrow(0, 0, e - s), w);
    }
  });
  return out;
}

// Gradients of cconv_forward: features [N_in, C_in], weights, fractions [M, 3] and
// window [M] (each only when asked; empty tensors otherwise).
std::vector<torch::Tensor> cconv_backward(torch::Tensor gout, torch::Tensor f, torch::Tensor w,
                                          torch::Tensor cell, torch::Tensor frac,
                                          torch::Tensor imp, torch::Tensor j,
                                          torch::Tensor splits, std::vector<int64_t> k,
                                          bool gather, bool need_f, bool need_w, bool need_geo) {
  check(gout, "grad", 2);
  const Geo g = make_geo(k, 1.0, 0, true, false);
  const int64_t k3 = g.k3(), c_in = f.size(1), c_out = w.size(1), n_out = splits.size(0) - 1;
  const int64_t n_in = f.size(0), m = j.size(0);
  const int nt = omp_get_max_threads();
  torch::Tensor gf, gw, gfrac, gimp;
  if (need_geo) {
    gfrac = torch::zeros({m, 3}, f.options());
    gimp = torch::zeros({m}, f.options());
  }
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "cconv_backward", [&] {
    const Pairs<scalar_t> P(f, cell, frac, imp, j, splits);
    const scalar_t* gop = gout.data_ptr<scalar_t>();
    scalar_t* gfp = need_geo ? gfrac.data_ptr<scalar_t>() : nullptr;
    scalar_t* gip = need_geo ? gimp.data_ptr<scalar_t>() : nullptr;
    if (gather) {
      const auto wi = weights_by_input(w, k3, c_in, c_out);  // [C_in, K3 C_out]
      torch::Tensor h, dh;
      if (need_geo) h = torch::mm(f, wi);
      const bool need_dh = need_f || need_w;
      if (need_dh) dh = torch::zeros({nt, n_in, k3 * c_out}, f.options());
      const scalar_t* hp = need_geo ? h.data_ptr<scalar_t>() : nullptr;
      scalar_t* dhp = need_dh ? dh.data_ptr<scalar_t>() : nullptr;
_Pragma("omp parallel")
      {
        scalar_t* mine = need_dh ? dhp + (int64_t)omp_get_thread_num() * n_in * k3 * c_out : nullptr;
        // Static: each thread sums the same pairs in the same order every run.
_Pragma("omp for schedule(static)")
        for (int64_t q = 0; q < n_out; ++q) {
          const scalar_t* go = gop + q * c_out;
          P.each(g, q, [&](int64_t p, const Corners<scalar_t>& c) {
            scalar_t gwk[8];
            for (int kk = 0; kk < 8; ++kk) {
              const int64_t off = (P.j[p] * k3 + c.cell[kk]) * c_out;
              if (need_geo) {
                scalar_t acc = 0;
                for (int64_t ch = 0; ch < c_out; ++ch) acc += go[ch] * hp[off + ch];
                gwk[kk] = acc;
              }
              if (need_dh) {
                const scalar_t wk = c.w[kk];
                for (int64_t ch = 0; ch < c_out; ++ch) mine[off + ch] += wk * go[ch];
              }
            }
            if (need_geo) corner_grads(c, gwk, P.imp[p], gfp + 3 * p, gip + p);
          });
        }
      }
      if (need_dh) {
        const auto dhs = dh.sum(0);  // [N_in, K3 C_out]
        if (need_f) gf = torch::mm(dhs, wi.t());
        if (need_w)
          gw = torch::mm(f.t(), dhs).view({c_in, k3, c_out}).permute({1, 0, 2}).reshape(
              {k3 * c_in, c_out});
      }
      return;
    }
    const int64_t row = k3 * c_in;
    const int64_t rows = block_rows(row);
    const int64_t cap = std::min(rows, std::max<int64_t>(n_out, 1));
    auto dG = torch::empty({cap, row}, f.options());
    torch::Tensor G, gfb;
    if (need_w) {
      G = torch::empty({cap, row}, f.options());
      gw = torch::zeros_like(w);
    }
    if (need_f) gfb = torch::zeros({nt, n_in, c_in}, f.options());
    const auto wt = w.t();
    for (int64_t s = 0; s < n_out; s += rows) {
      const int64_t e = std::min(n_out, s + rows);
      const auto go_blk = gout.narrow(0, s, e - s);
      auto dgb = dG.narrow(0, 0, e - s);
      torch::mm_out(dgb, go_blk, wt);
      if (need_w) {
        scatter_block(g, P, s, e, G.data_ptr<scalar_t>());
        gw.addmm_(G.narrow(0, 0, e - s).t(), go_blk);
      }
      if (!(need_f || need_geo)) continue;
      const scalar_t* dgp = dG.data_ptr<scalar_t>();
      scalar_t* gfbp = need_f ? gfb.data_ptr<scalar_t>() : nullptr;
_Pragma("omp parallel")
      {
        scalar_t* mine = need_f ? gfbp + (int64_t)omp_get_thread_num() * n_in * c_in : nullptr;
        // Static: each thread sums the same pairs in the same order every run.
_Pragma("omp for schedule(static)")
        for (int64_t q = s; q < e; ++q) {
          const scalar_t* dq = dgp + (q - s) * row;
          P.each(g, q, [&](int64_t p, const Corners<scalar_t>& c) {
            scalar_t* gj = need_f ? mine + P.j[p] * c_in : nullptr;
            scalar_t gwk[8];
            corner_backward(c, P.f + P.j[p] * c_in, c_in, dq, need_geo ? gwk : nullptr, gj);
            if (need_geo) corner_grads(c, gwk, P.imp[p], gfp + 3 * p, gip + p);
          });
        }
      }
    }
    if (need_f) gf = gfb.sum(0);
  });
  auto none = torch::Tensor();
  return {need_f ? gf : none, need_w ? gw : none, need_geo ? gfrac : none, need_geo ? gimp : none};
}

// A cell list of points: points sorted by cell (cells of edge h), so that a query can
// visit the 27 cells around its own. The grid's origin is the corner of the points'
// and the queries' box, so cell coordinates are never negative.
template <typename T>
struct CellList {
  using Cell = std::array<int64_t, 3>;
  const T* p;
  double lo[3] = {1e300, 1e300, 1e300};
  double h;
  std::vector<Cell> cells;
  std::vector<int64_t> start, order;

  CellList(const T* p_, int64_t np_, const T* q, int64_t nq, double h_) : p(p_), h(h_) {
    for (int64_t i = 0; i < np_; ++i)
      for (int a = 0; a < 3; ++a) lo[a] = std::min(lo[a], (double)p[i * 3 + a]);
    for (int64_t i = 0; i < nq; ++i)
      for (int a = 0; a < 3; ++a) lo[a] = std::min(lo[a], (double)q[i * 3 + a]);
    std::vector<Cell> pc(np_);
    order.resize(np_);
    for (int64_t i = 0; i < np_; ++i) { pc[i] = cell_of(p + i * 3); order[i] = i; }
    std::sort(order.begin(), order.end(), [&](int64_t a, int64_t b) {
      return pc[a] != pc[b] ? pc[a] < pc[b] : a < b;
    });
    for (int64_t k = 0; k < np_; ++k) {
      if (k == 0 || pc[order[k]] != cells.back()) { cells.push_back(pc[order[k]]); start.push_back(k); }
    }
    start.push_back(np_);
  }

  Cell cell_of(const T* x) const {
    return Cell{(int64_t)std::floor(((double)x[0] - lo[0]) / h),
                (int64_t)std::floor(((double)x[1] - lo[1]) / h),
                (int64_t)std::floor(((double)x[2] - lo[2]) / h)};
  }

  // Calls emit(j, d2) for every point in the 27 cells around x (d2 in T, as the torch
  // reference computes it: (dx*dx + dy*dy) + dz*dz).
  template <typename F>
  void visit(const T* x, F&& emit) const {
    const Cell c = cell_of(x);
    for (int64_t dx = -1; dx <= 1; ++dx)
      for (int64_t dy = -1; dy <= 1; ++dy)
        for (int64_t dz = -1; dz <= 1; ++dz) {
          const Cell t{c[0] + dx, c[1] + dy, c[2] + dz};
          auto it = std::lower_bound(cells.begin(), cells.end(), t);
          if (it == cells.end() || *it != t) continue;
          const int64_t ci = it - cells.begin();
          for (int64_t k = start[ci]; k < start[ci + 1]; ++k) {
            const int64_t jj = order[k];
            const T* y = p + jj * 3;
            const T ex = x[0] - y[0], ey = x[1] - y[1], ez = x[2] - y[2];
            emit(jj, (ex * ex + ey * ey) + ez * ez);
          }
        }
  }
};

// A dense cell list: points counting-sorted into the cells of a grid over the points'
// and the queries' box, with one start offset per cell, so a query finds its 27 cells by
// index (the x-y-z neighbours along z are one contiguous run). Stable, so each cell's
// points are in index order. ``ok`` is false when the grid would be too large (points
// far apart); CellList, which stores occupied cells only, is the fallback.
template <typename T>
struct DenseGrid {
  const T* p;
  double lo[3] = {1e300, 1e300, 1e300};
  double h;
  int64_t dims[3] = {1, 1, 1};
  std::vector<int64_t> start, order;
  bool ok = false;

  DenseGrid(const T* p_, int64_t np_, const T* q, int64_t nq, double h_, int64_t max_cells)
      : p(p_), h(h_) {
    double hi[3] = {-1e300, -1e300, -1e300};
    auto grow = [&](const T* x, int64_t n) {
      for (int64_t i = 0; i < n; ++i)
        for (int a = 0; a < 3; ++a) {
          lo[a] = std::min(lo[a], (double)x[i * 3 + a]);
          hi[a] = std::max(hi[a], (double)x[i * 3 + a]);
        }
    };
    grow(p, np_);
    grow(q, nq);
    double cells = 1;
    for (int a = 0; a < 3; ++a) {
      dims[a] = (int64_t)std::floor((hi[a] - lo[a]) / h) + 1;
      cells *= (double)dims[a];
    }
    if (cells > (double)max_cells) return;
    ok = true;
    const int64_t n_cells = dims[0] * dims[1] * dims[2];
    std::vector<int64_t> id(np_);
    start.assign(n_cells + 1, 0);
    for (int64_t i = 0; i < np_; ++i) {
      int64_t c[3];
      coords(p + i * 3, c);
      id[i] = (c[0] * dims[1] + c[1]) * dims[2] + c[2];
      ++start[id[i] + 1];
    }
    for (int64_t c = 0; c < n_cells; ++c) start[c + 1] += start[c];
    order.resize(np_);
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < np_; ++i) order[fill[id[i]]++] = i;
  }

  void coords(const T* x, int64_t c[3]) const {
    for (int a = 0; a < 3; ++a)
      c[a] = std::min<int64_t>(dims[a] - 1, (int64_t)std::floor(((double)x[a] - lo[a]) / h));
  }

  template <typename F>
  void visit(const T* x, F&& emit) const {
    int64_t c[3];
    coords(x, c);
    const int64_t z0 = std::max<int64_t>(c[2] - 1, 0), z1 = std::min<int64_t>(c[2] + 1, dims[2] - 1);
    for (int64_t ax = std::max<int64_t>(c[0] - 1, 0); ax <= std::min<int64_t>(c[0] + 1, dims[0] - 1); ++ax)
      for (int64_t ay = std::max<int64_t>(c[1] - 1, 0); ay <= std::min<int64_t>(c[1] + 1, dims[1] - 1); ++ay) {
        const int64_t row = (ax * dims[1] + ay) * dims[2];
        for (int64_t k = start[row + z0]; k < start[row + z1 + 1]; ++k) {
          const int64_t jj = order[k];
          const T* y = p + jj * 3;
          const T ex = x[0] - y[0], ey = x[1] - y[1], ez = x[2] - y[2];
          emit(jj, (ex * ex + ey * ey) + ez * ez);
        }
      }
  }
};

template <typename I>
inline void sort_small(I* a, int64_t n) {
  if (n > 64) {
    std::sort(a, a + n);
    return;
  }
  for (int64_t i = 1; i < n; ++i) {
    const I v = a[i];
    int64_t k = i;
    while (k > 0 && a[k - 1] > v) { a[k] = a[k - 1]; --k; }
    a[k] = v;
  }
}

// Fixed-radius search in one parallel pass: each thread takes a contiguous range of
// queries (static schedule, in thread order) and appends its pairs to its own list; the
// lists are then laid end to end. Pairs come sorted by query and, within a query, by
// point index.
template <typename T, typename Grid>
std::vector<torch::Tensor> radius_search_grid(const Grid& grid, const T* q, int64_t nq,
                                              double radius, bool exclude_self) {
  const T r2 = (T)(radius * radius);
  const int nt = omp_get_max_threads();
  std::vector<std::vector<int64_t>> found(nt);
  auto splits = torch::zeros({nq + 1}, torch::kLong);
  int64_t* sp = splits.data_ptr<int64_t>();
  _Pragma("omp parallel")
  {
    std::vector<int64_t>& mine = found[omp_get_thread_num()];
    mine.reserve(64 * (nq / nt + 1));
    _Pragma("omp for schedule(static)")
    for (int64_t i = 0; i < nq; ++i) {
      const size_t before = mine.size();
      grid.visit(q + i * 3, [&](int64_t jj, T d2) {
        if (d2 <= r2 && !(exclude_self && jj == i)) mine.push_back(jj);
      });
      sort_small(mine.data() + before, (int64_t)(mine.size() - before));
      sp[i + 1] = (int64_t)(mine.size() - before);
    }
  }
  for (int64_t i = 0; i < nq; ++i) sp[i + 1] += sp[i];
  auto qi = torch::empty({sp[nq]}, torch::kLong);
  auto pj = torch::empty({sp[nq]}, torch::kLong);
  int64_t* qo = qi.data_ptr<int64_t>();
  int64_t* po = pj.data_ptr<int64_t>();
  int64_t at = 0;
  for (int t = 0; t < nt; ++t) {
    std::copy(found[t].begin(), found[t].end(), po + at);
    at += (int64_t)found[t].size();
  }
  _Pragma("omp parallel for schedule(static)")
  for (int64_t i = 0; i < nq; ++i)
    for (int64_t k = sp[i]; k < sp[i + 1]; ++k) qo[k] = i;
  return {qi, pj, splits};
}

template <typename T>
std::vector<torch::Tensor> radius_search_impl(const torch::Tensor& qt, const torch::Tensor& pt,
                                              double radius, bool exclude_self) {
  const int64_t nq = qt.size(0), np_ = pt.size(0);
  const T* q = qt.data_ptr<T>();
  const int64_t max_cells = std::max<int64_t>(1 << 22, 8 * (np_ + nq));
  const DenseGrid<T> dense(pt.data_ptr<T>(), np_, q, nq, radius, max_cells);
  if (dense.ok) return radius_search_grid<T>(dense, q, nq, radius, exclude_self);
  const CellList<T> sparse(pt.data_ptr<T>(), np_, q, nq, radius);
  return radius_search_grid<T>(sparse, q, nq, radius, exclude_self);
}

// The k nearest points within the radius of each query, nearest first (ties: lower
// index first), by insertion into a per-query list of k: index [Q, k] (0 where there
// are fewer) and count [Q].
template <typename T>
std::vector<torch::Tensor> knn_radius_impl(const torch::Tensor& qt, const torch::Tensor& pt,
                                           double radius, int64_t k) {
  const int64_t nq = qt.size(0), np_ = pt.size(0);
  const T* q = qt.data_ptr<T>();
  const CellList<T> grid(pt.data_ptr<T>(), np_, q, nq, radius);
  const T r2 = (T)(radius * radius);
  auto index = torch::zeros({nq, k}, torch::kLong);
  auto count = torch::zeros({nq}, torch::kLong);
  int64_t* io = index.data_ptr<int64_t>();
  int64_t* co = count.data_ptr<int64_t>();
_Pragma("omp parallel")
  {
    std::vector<T> bd(k);
    std::vector<int64_t> bj(k);
_Pragma("omp for schedule(dynamic, 256)")
    for (int64_t i = 0; i < nq; ++i) {
      int64_t n = 0;
      grid.visit(q + i * 3, [&](int64_t jj, T d2) {
        if (d2 > r2) return;
        if (n == k && (d2 > bd[k - 1] || (d2 == bd[k - 1] && jj > bj[k - 1]))) return;
        int64_t pos = n < k ? n++ : k - 1;
        while (pos > 0 && (bd[pos - 1] > d2 || (bd[pos - 1] == d2 && bj[pos - 1] > jj))) {
          bd[pos] = bd[pos - 1];
          bj[pos] = bj[pos - 1];
          --pos;
        }
        bd[pos] = d2;
        bj[pos] = jj;
      });
      for (int64_t a = 0; a < n; ++a) io[i * k + a] = bj[a];
      co[i] = n;
    }
  }
  return {index, count};
}

std::vector<torch::Tensor> knn_radius(torch::Tensor queries, torch::Tensor points, double radius,
                                      int64_t k) {
  check(queries, "queries", 2); check(points, "points", 2);
  TORCH_CHECK(queries.scalar_type() == points.scalar_type(), "queries and points differ in dtype");
  TORCH_CHECK(k >= 1, "k must be >= 1");
  TORCH_CHECK(radius > 0, "radius must be positive");
  TORCH_CHECK(queries.size(1) == 3 && points.size(1) == 3, "queries and points must be [N, 3]");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "knn_radius", [&] {
    out = knn_radius_impl<scalar_t>(queries, points, radius, k);
  });
  return out;
}

std::vector<torch::Tensor> radius_search(torch::Tensor queries, torch::Tensor points,
                                         double radius, bool exclude_self) {
  check(queries, "queries", 2); check(points, "points", 2);
  TORCH_CHECK(queries.scalar_type() == points.scalar_type(), "queries and points differ in dtype");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "radius_search", [&] {
    out = radius_search_impl<scalar_t>(queries, points, radius, exclude_self);
  });
  return out;
}

// The pairs of a longer candidate list (a Verlet list: a search at radius + skin) that
// lie within the radius now, with the same distance arithmetic as radius_search, so the
// result equals a fresh search pair for pair, in the same order.
std::vector<torch::Tensor> refine_pairs(torch::Tensor queries, torch::Tensor points,
                                        torch::Tensor cand_j, torch::Tensor cand_splits,
                                        double radius) {
  check(queries, "queries", 2); check(points, "points", 2);
  check(cand_j, "point_index", 1); check(cand_splits, "row_splits", 1);
  TORCH_CHECK(queries.scalar_type() == points.scalar_type(), "queries and points differ in dtype");
  const int64_t nq = cand_splits.size(0) - 1;
  TORCH_CHECK(queries.size(0) == nq, "the candidate list has ", nq, " queries, not ",
              queries.size(0));
  auto splits = torch::zeros({nq + 1}, torch::kLong);
  torch::Tensor qi, pj;
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "refine_pairs", [&] {
    using T = scalar_t;
    const T* q = queries.data_ptr<T>();
    const T* p = points.data_ptr<T>();
    const int64_t* cj = cand_j.data_ptr<int64_t>();
    const int64_t* cs = cand_splits.data_ptr<int64_t>();
    const T r2 = (T)(radius * radius);
    auto keep = [&](int64_t i, int64_t jj) {
      const T* x = q + i * 3;
      const T* y = p + jj * 3;
      const T ex = x[0] - y[0], ey = x[1] - y[1], ez = x[2] - y[2];
      return (ex * ex + ey * ey) + ez * ez <= r2;
    };
    int64_t* sp = splits.data_ptr<int64_t>();
_Pragma("omp parallel for schedule(dynamic, 256)")
    for (int64_t i = 0; i < nq; ++i) {
      int64_t n = 0;
      for (int64_t k = cs[i]; k < cs[i + 1]; ++k) n += keep(i, cj[k]);
      sp[i + 1] = n;
    }
    for (int64_t i = 0; i < nq; ++i) sp[i + 1] += sp[i];
    qi = torch::empty({sp[nq]}, torch::kLong);
    pj = torch::empty({sp[nq]}, torch::kLong);
    int64_t* qo = qi.data_ptr<int64_t>();
    int64_t* po = pj.data_ptr<int64_t>();
_Pragma("omp parallel for schedule(dynamic, 256)")
    for (int64_t i = 0; i < nq; ++i) {
      int64_t n = sp[i];
      for (int64_t k = cs[i]; k < cs[i + 1]; ++k)
        if (keep(i, cj[k])) { qo[n] = i; po[n++] = cj[k]; }
    }
  });
  return {qi, pj, splits};
}

// ------------------------------------------------------- SPH viscosity (issue 24)
// The Standard viscosity's graph Laplacian, (L v)_i = sum_j c_ij x_ij (x_ij . (v_i - v_j)),
// over pairs sorted by i (row splits), and the backward-Euler solve (I + dt L) v' = b by
// conjugate gradients, the loop of sph_viscosity.conjugate_gradients in one call: one
// pass over the pairs a product, no matrices built, a thread owning whole rows.
namespace {

// out = L v (add_v false) or v + scale L v (add_v true).
template <class T>
void pair_laplacian_t(const T* v, const T* x, const T* c, const int64_t* j, const int64_t* sp,
                      int64_t n, bool add_v, T scale, T* out) {
  _Pragma("omp parallel for schedule(static)")
  for (int64_t i = 0; i < n; ++i) {
    const T v0 = v[3 * i], v1 = v[3 * i + 1], v2 = v[3 * i + 2];
    T a0 = 0, a1 = 0, a2 = 0;
    for (int64_t p = sp[i]; p < sp[i + 1]; ++p) {
      const T* xp = x + 3 * p;
      const T* vj = v + 3 * j[p];
      const T s = c[p] * ((v0 - vj[0]) * xp[0] + (v1 - vj[1]) * xp[1] + (v2 - vj[2]) * xp[2]);
      a0 += s * xp[0];
      a1 += s * xp[1];
      a2 += s * xp[2];
    }
    if (!add_v) {
      out[3 * i] = a0; out[3 * i + 1] = a1; out[3 * i + 2] = a2;
    } else {
      out[3 * i] = v0 + scale * a0;
      out[3 * i + 1] = v1 + scale * a1;
      out[3 * i + 2] = v2 + scale * a2;
    }
  }
}

void check_pairs(const torch::Tensor& v, const torch::Tensor& x, const torch::Tensor& c,
                 const torch::Tensor& j, const torch::Tensor& splits) {
  TORCH_CHECK(v.device().is_cpu() && v.dim() == 2 && v.size(1) == 3 && v.is_contiguous(),
              "v must be a contiguous CPU [N, 3] tensor");
  TORCH_CHECK(x.scalar_type() == v.scalar_type() && c.scalar_type() == v.scalar_type(),
              "x and c must have v's dtype");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3 && x.is_contiguous() && c.is_contiguous() &&
                  c.size(0) == x.size(0) && j.size(0) == x.size(0) && j.is_contiguous(),
              "x [M, 3], c [M] and j [M] must be contiguous and agree");
  TORCH_CHECK(j.scalar_type() == torch::kLong && splits.scalar_type() == torch::kLong &&
                  splits.size(0) == v.size(0) + 1 && splits.is_contiguous(),
              "j and splits must be int64, splits [N + 1]");
}

template <class T>
double dot(const T* a, const T* b, int64_t m) {
  double s = 0;
  for (int64_t k = 0; k < m; ++k) s += double(a[k]) * double(b[k]);
  return s;
}

}  // namespace

torch::Tensor pair_laplacian(torch::Tensor v, torch::Tensor x, torch::Tensor c, torch::Tensor j,
                             torch::Tensor splits) {
  check_pairs(v, x, c, j, splits);
  auto out = torch::empty_like(v);
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "pair_laplacian", [&] {
    pair_laplacian_t<scalar_t>(v.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(),
                               c.data_ptr<scalar_t>(), j.data_ptr<int64_t>(),
                               splits.data_ptr<int64_t>(), v.size(0), false, scalar_t(0),
                               out.data_ptr<scalar_t>());
  });
  return out;
}

// (I + dt L) v = b from v = b, at most `iterations` steps, stopping once |r|^2 falls to
// tol^2 |b|^2 (+1e-30): the same recurrence and rule as the Python loop, its sums in
// double. Returns v and the number of steps taken.
std::vector<torch::Tensor> backward_euler_cg(torch::Tensor b, torch::Tensor x, torch::Tensor c,
                                             torch::Tensor j, torch::Tensor splits, double dt,
                                             int64_t iterations, double tol) {
  check_pairs(b, x, c, j, splits);
  auto v = b.clone();
  int64_t steps = 0;
  AT_DISPATCH_FLOATING_TYPES(b.scalar_type(), "backward_euler_cg", [&] {
    using T = scalar_t;
    const int64_t n = b.size(0), m = 3 * n;
    const T* xp = x.data_ptr<T>();
    const T* cp = c.data_ptr<T>();
    const int64_t* jp = j.data_ptr<int64_t>();
    const int64_t* sp = splits.data_ptr<int64_t>();
    T* vp = v.data_ptr<T>();
    const T* bp = b.data_ptr<T>();
    std::vector<T> r(m), p(m), ap(m);
    pair_laplacian_t<T>(vp, xp, cp, jp, sp, n, true, T(dt), ap.data());
    for (int64_t k = 0; k < m; ++k) r[k] = bp[k] - ap[k];
    p = r;
    double rs = dot(r.data(), r.data(), m);
    const double stop = tol * tol * dot(bp, bp, m) + 1e-30;
    for (; steps < iterations; ++steps) {
      if (rs <= stop) break;
      pair_laplacian_t<T>(p.data(), xp, cp, jp, sp, n, true, T(dt), ap.data());
      const T alpha = T(rs / std::max(dot(p.data(), ap.data(), m), 1e-30));
      for (int64_t k = 0; k < m; ++k) {
        vp[k] += alpha * p[k];
        r[k] -= alpha * ap[k];
      }
      const double rs_new = dot(r.data(), r.data(), m);
      const T beta = T(rs_new / std::max(rs, 1e-30));
      for (int64_t k = 0; k < m; ++k) p[k] = r[k] + beta * p[k];
      rs = rs_new;
    }
  });
  return {v, torch::tensor(steps)};
}

// ------------------------------------------------- density relaxation (issue 24)
// liphys.models.relax's iterations without a gradient (rollouts): the same formulas in
// one pass over the pairs for the multipliers and one for the moves, pairs sorted by i.
namespace {

constexpr double kPi = 3.14159265358979323846;

template <class T>
struct RelaxKernel {
  T h, vol, ell, k;
  explicit RelaxKernel(double radius, double support)
      : h(T(support * radius)), vol(T(8 * radius * radius * radius)),
        ell(T(48.0 / (kPi * std::pow(support * radius, 3)))),
        k(T(8.0 / (kPi * std::pow(support * radius, 3)))) {}
  // phi(r) >= 0 with grad W(x) = -phi(|x|) x (sph_viscosity.grad_factor)
  T phi(T r) const {
    const T q = r / h;
    if (q <= T(0.5)) return ell * (T(2) - T(3) * q) / (h * h);
    if (q <= T(1)) return ell * (T(1) - q) * (T(1) - q) / (std::max(r, T(1e-12)) * h);
    return T(0);
  }
  // W(r) (relax.kernel)
  T w(T r) const {
    const T q = r / h;
    if (q <= T(0.5)) return k * (T(6) * q * q * q - T(6) * q * q + T(1));
    if (q <= T(1)) return T(2) * k * (T(1) - q) * (T(1) - q) * (T(1) - q);
    return T(0);
  }
};

template <class T>
void relax_t(T* pos, const int64_t* j, const int64_t* sp, int64_t n, double radius,
             double support, int64_t iterations, double rest, double omega, double max_step,
             double eps) {
  const RelaxKernel<T> kern(radius, support);
  const T w0 = kern.w(T(0));
  std::vector<T> lam(n), dx(3 * n);
  for (int64_t it = 0; it < iterations; ++it) {
    _Pragma("omp parallel for schedule(static)")
    for (int64_t i = 0; i < n; ++i) {
      T gs0 = 0, gs1 = 0, gs2 = 0, sq = 0, wsum = 0;
      for (int64_t p = sp[i]; p < sp[i + 1]; ++p) {
        const T* pj = pos + 3 * j[p];
        const T x0 = pos[3 * i] - pj[0], x1 = pos[3 * i + 1] - pj[1], x2 = pos[3 * i + 2] - pj[2];
        const T r = std::sqrt(x0 * x0 + x1 * x1 + x2 * x2 + T(1e-24));
        const T f = kern.vol * kern.phi(r);
        const T g0 = f * x0, g1 = f * x1, g2 = f * x2;
        gs0 += g0; gs1 += g1; gs2 += g2;
        sq += g0 * g0 + g1 * g1 + g2 * g2;
        wsum += kern.w(r);
      }
      const T rho = kern.vol * (wsum + w0);
      const T denom = gs0 * gs0 + gs1 * gs1 + gs2 * gs2 + sq;
      lam[i] = -std::max(rho - T(rest), T(0)) / (denom + T(eps));
    }
    T largest = 0;
    _Pragma("omp parallel for schedule(static) reduction(max : largest)")
    for (int64_t i = 0; i < n; ++i) {
      T d0 = 0, d1 = 0, d2 = 0;
      for (int64_t p = sp[i]; p < sp[i + 1]; ++p) {
        const T* pj = pos + 3 * j[p];
        const T x0 = pos[3 * i] - pj[0], x1 = pos[3 * i + 1] - pj[1], x2 = pos[3 * i + 2] - pj[2];
        const T r = std::sqrt(x0 * x0 + x1 * x1 + x2 * x2 + T(1e-24));
        const T f = (lam[i] + lam[j[p]]) * kern.vol * kern.phi(r);
        d0 += f * x0; d1 += f * x1; d2 += f * x2;
      }
      dx[3 * i] = -T(omega) * d0;
      dx[3 * i + 1] = -T(omega) * d1;
      dx[3 * i + 2] = -T(omega) * d2;
      largest = std::max(largest, std::sqrt(dx[3 * i] * dx[3 * i] + dx[3 * i + 1] * dx[3 * i + 1] +
                                            dx[3 * i + 2] * dx[3 * i + 2]));
    }
    const T scale = std::min(T(max_step * radius) / std::max(largest, T(1e-30)), T(1));
    for (int64_t k = 0; k < 3 * n; ++k) pos[k] += dx[k] * scale;
  }
}

}  // namespace

torch::Tensor density_relax(torch::Tensor positions, torch::Tensor j, torch::Tensor splits,
                            double radius, double support, int64_t iterations, double rest,
                            double omega, double max_step, double eps) {
  TORCH_CHECK(positions.device().is_cpu() && positions.dim() == 2 && positions.size(1) == 3,
              "positions must be a CPU [N, 3] tensor");
  TORCH_CHECK(j.scalar_type() == torch::kLong && splits.scalar_type() == torch::kLong &&
                  splits.size(0) == positions.size(0) + 1,
              "j and splits must be int64, splits [N + 1]");
  auto pos = positions.contiguous().clone();
  auto jc = j.contiguous(), sc = splits.contiguous();
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "density_relax", [&] {
    relax_t<scalar_t>(pos.data_ptr<scalar_t>(), jc.data_ptr<int64_t>(), sc.data_ptr<int64_t>(),
                      pos.size(0), radius, support, iterations, rest, omega, max_step, eps);
  });
  return pos;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("radius_search", &radius_search, "fixed-radius neighbour search (cell list)");
  m.def("knn_radius", &knn_radius, "the k nearest points within a radius (cell list)");
  m.def("refine_pairs", &refine_pairs, "the pairs of a candidate list within a radius");
  m.def("set_simd_geometry", &set_simd_geometry, "float32 geometry: vectorised (True) or scalar");
  m.def("set_packed_gemm", &set_packed_gemm,
        "float32 forward contraction GEMM: packed AVX2 (True) or the library's");
  m.def("set_wide_tile", &set_wide_tile,
        "packed GEMM with C_out a multiple of 32: the AVX-512 32-column tile (True) or AVX2's");
  m.def("has_wide_tile", &has_wide_tile, "whether this build has the AVX-512 tile");
  m.def("set_gemm_bf16", &set_gemm_bf16,
        "forward contractions' GEMM in bfloat16 with float32 sums (True) or float32");
  m.def("has_bf16_tile", &has_bf16_tile, "whether this build has the AVX512_BF16 tile");
  m.def("pair_geometry", &pair_geometry, "CConv per-pair cells, fractions and window");
  m.def("pair_geometry_backward", &pair_geometry_backward, "positions' gradient of pair_geometry");
  m.def("cconv_forward", &cconv_forward, "CConv contraction in blocks of queries");
  m.def("cconv_backward", &cconv_backward, "gradients of cconv_forward");
  m.def("pair_laplacian", &pair_laplacian, "SPH viscosity's L v over pairs sorted by i");
  m.def("backward_euler_cg", &backward_euler_cg, "(I + dt L) v = b by conjugate gradients");
  m.def("density_relax", &density_relax, "density relaxation iterations, no gradient");
}
