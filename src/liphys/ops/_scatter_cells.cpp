// Fused CPU kernels of liphys.ops: the fixed-radius search, and for ContinuousConv scattering interpolation-weighted
// features into each query's kernel cells, and the two gradients of that scatter.
//
//   G[q, cell[p, c], :] += w[p, c] * f[j[p], :]     for every pair p of query q, corner c
//
// Pairs are grouped by query (row_splits), so each thread owns whole rows of G and needs
// no atomics; the feature gradient walks the pairs grouped by input point (perm, splits).
#include <torch/extension.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <vector>

namespace {

void check(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions");
}

template <typename T>
void scatter_rows(const T* f, const T* w, const int64_t* cell, const int64_t* j,
                  const int64_t* splits, int64_t n_out, int64_t k3, int64_t c, T* g) {
#pragma omp parallel for schedule(dynamic, 16)
  for (int64_t q = 0; q < n_out; ++q) {
    T* gq = g + q * k3 * c;
    std::fill(gq, gq + k3 * c, T(0));  // zeroed by the owning thread: no serial memset
    for (int64_t p = splits[q]; p < splits[q + 1]; ++p) {
      const T* fj = f + j[p] * c;
      for (int k = 0; k < 8; ++k) {
        const T wk = w[p * 8 + k];
        T* dst = gq + cell[p * 8 + k] * c;
        for (int64_t ch = 0; ch < c; ++ch) dst[ch] += wk * fj[ch];
      }
    }
  }
}

template <typename T>
void grad_weights(const T* f, const T* gg, const int64_t* cell, const int64_t* qi,
                  const int64_t* j, int64_t m, int64_t k3, int64_t c, T* gw) {
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < m; ++p) {
    const T* fj = f + j[p] * c;
    const T* gq = gg + qi[p] * k3 * c;
    for (int k = 0; k < 8; ++k) {
      const T* src = gq + cell[p * 8 + k] * c;
      T acc = 0;
      for (int64_t ch = 0; ch < c; ++ch) acc += src[ch] * fj[ch];
      gw[p * 8 + k] = acc;
    }
  }
}

template <typename T>
void grad_features(const T* gg, const T* w, const int64_t* cell, const int64_t* qi,
                   const int64_t* perm, const int64_t* splits, int64_t n_in, int64_t k3,
                   int64_t c, T* gf) {
#pragma omp parallel for schedule(dynamic, 16)
  for (int64_t jj = 0; jj < n_in; ++jj) {
    T* dst = gf + jj * c;
    std::fill(dst, dst + c, T(0));
    for (int64_t s = splits[jj]; s < splits[jj + 1]; ++s) {
      const int64_t p = perm[s];
      const T* gq = gg + qi[p] * k3 * c;
      for (int k = 0; k < 8; ++k) {
        const T wk = w[p * 8 + k];
        const T* src = gq + cell[p * 8 + k] * c;
        for (int64_t ch = 0; ch < c; ++ch) dst[ch] += wk * src[ch];
      }
    }
  }
}

}  // namespace

torch::Tensor scatter_cells(torch::Tensor f, torch::Tensor w, torch::Tensor cell,
                            torch::Tensor j, torch::Tensor splits, int64_t k3) {
  check(f, "features", 2); check(w, "weights", 2); check(cell, "cells", 2);
  check(j, "point_index", 1); check(splits, "row_splits", 1);
  const int64_t n_out = splits.size(0) - 1, c = f.size(1);
  auto g = torch::empty({n_out, k3, c}, f.options());
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "scatter_cells", [&] {
    scatter_rows<scalar_t>(f.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
                           cell.data_ptr<int64_t>(), j.data_ptr<int64_t>(),
                           splits.data_ptr<int64_t>(), n_out, k3, c, g.data_ptr<scalar_t>());
  });
  return g;
}

std::vector<torch::Tensor> scatter_cells_backward(
    torch::Tensor grad_g, torch::Tensor f, torch::Tensor w, torch::Tensor cell,
    torch::Tensor qi, torch::Tensor j, torch::Tensor perm_j, torch::Tensor splits_j,
    bool need_f, bool need_w) {
  check(grad_g, "grad", 3);
  const int64_t k3 = grad_g.size(1), c = grad_g.size(2), m = w.size(0);
  const int64_t n_in = f.size(0);
  torch::Tensor gf, gw;
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "scatter_cells_backward", [&] {
    if (need_w) {
      gw = torch::empty_like(w);
      grad_weights<scalar_t>(f.data_ptr<scalar_t>(), grad_g.data_ptr<scalar_t>(),
                             cell.data_ptr<int64_t>(), qi.data_ptr<int64_t>(),
                             j.data_ptr<int64_t>(), m, k3, c, gw.data_ptr<scalar_t>());
    }
    if (need_f) {
      gf = torch::empty_like(f);
      grad_features<scalar_t>(grad_g.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
                              cell.data_ptr<int64_t>(), qi.data_ptr<int64_t>(),
                              perm_j.data_ptr<int64_t>(), splits_j.data_ptr<int64_t>(),
                              n_in, k3, c, gf.data_ptr<scalar_t>());
    }
  });
  return {gf, gw};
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

// Fixed-radius search: two parallel passes (count, then fill) give the pairs sorted by
// query and, within a query, by point index.
template <typename T>
std::vector<torch::Tensor> radius_search_impl(const torch::Tensor& qt, const torch::Tensor& pt,
                                              double radius, bool exclude_self) {
  const int64_t nq = qt.size(0), np_ = pt.size(0);
  const T* q = qt.data_ptr<T>();
  const CellList<T> grid(pt.data_ptr<T>(), np_, q, nq, radius);
  const T r2 = (T)(radius * radius);
  auto visit = [&](int64_t i, auto&& emit) {
    grid.visit(q + i * 3, [&](int64_t jj, T d2) {
      if (d2 <= r2 && !(exclude_self && jj == i)) emit(jj);
    });
  };
  auto splits = torch::zeros({nq + 1}, torch::kLong);
  int64_t* sp = splits.data_ptr<int64_t>();
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t i = 0; i < nq; ++i) {
    int64_t n = 0;
    visit(i, [&](int64_t) { ++n; });
    sp[i + 1] = n;
  }
  for (int64_t i = 0; i < nq; ++i) sp[i + 1] += sp[i];
  auto qi = torch::empty({sp[nq]}, torch::kLong);
  auto pj = torch::empty({sp[nq]}, torch::kLong);
  int64_t* qo = qi.data_ptr<int64_t>();
  int64_t* po = pj.data_ptr<int64_t>();
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t i = 0; i < nq; ++i) {
    int64_t k = sp[i];
    visit(i, [&](int64_t jj) { qo[k] = i; po[k++] = jj; });
    std::sort(po + sp[i], po + sp[i + 1]);
  }
  return {qi, pj, splits};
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
#pragma omp parallel
  {
    std::vector<T> bd(k);
    std::vector<int64_t> bj(k);
#pragma omp for schedule(dynamic, 256)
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

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("radius_search", &radius_search, "fixed-radius neighbour search (cell list)");
  m.def("knn_radius", &knn_radius, "the k nearest points within a radius (cell list)");
  m.def("scatter_cells", &scatter_cells, "G[q, cell] += w * f[j] over query rows");
  m.def("scatter_cells_backward", &scatter_cells_backward, "gradients of scatter_cells");
}
