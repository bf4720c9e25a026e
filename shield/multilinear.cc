// Multilinear interpolation of a packed HJ value table, as an XLA FFI custom call on the CPU.
//
// The same interpolant as shield/value_function.py's pure-JAX path, for its fully packed
// layout (one row of the 2^D corner values of a cell per cell): per query, the cell and the
// fractions of every axis, one contiguous row of 2^D floats, and the fold one axis at a time
// (first axis most significant), with the partial derivatives folded alongside. XLA's CPU
// gather recomputes a query's index arithmetic for every gathered scalar and cannot keep the
// fold's intermediates between the value and the gradient's components; this loop does each
// once (docs/value_functions.md, "Native kernel"). Compiled and loaded by shield/native.py.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kMaxDims = 6;
// Below this many queries one thread does all: starting threads costs more than it saves.
constexpr int64_t kQueriesPerThread = 16384;

struct Lattice {
  int dims;
  float nodes[kMaxDims];    // nodes per axis, as float (the fractions' upper bounds)
  int64_t cells[kMaxDims];  // cells per axis: nodes, or nodes - 1 if not periodic
  float lo[kMaxDims];
  float inv_spacing[kMaxDims];
  bool periodic[kMaxDims];
  bool position[kMaxDims];  // beyond the grid on this axis means "far": zero gradient
  int64_t rows;
};

// Queries go in blocks of kBlock, every step a loop over the block that the compiler
// vectorises. A table far larger than the caches is read at random, so the loop is pipelined:
// while one block is folded, the rows of the next are already located and being prefetched.
constexpr int kBlock = 64;

// Where the queries' coordinates come from: ``x`` (n, D), the relative states themselves, or
// EV-HV pairs, transformed here as shield/relative.py's relative_state: EV states ``ego``
// (n, 4) [px, py, θ, v] with ``trig`` (n, 2) = cos θ, sin θ, and HV states ``other``
// (period, 4), query q pairing ego q with other q % period.
struct Queries {
  const float* x = nullptr;
  const float* ego = nullptr;
  const float* trig = nullptr;
  const float* other = nullptr;
  int64_t period = 1;
};

constexpr float kTwoPi = 6.28318530717958647692f;

template <int D>
void Load(const Queries& qs, int64_t first, int64_t end, float (*xs)[kBlock]) {
  if (qs.x != nullptr) {
    for (int b = 0; b < kBlock; ++b) {
      const float* xq = qs.x + std::min(first + b, end - 1) * D;
      for (int i = 0; i < D; ++i) xs[i][b] = xq[i];
    }
    return;
  }
  for (int b = 0; b < kBlock; ++b) {
    const int64_t q = std::min(first + b, end - 1);
    const float* e = qs.ego + q * 4;
    const float* o = qs.other + (q % qs.period) * 4;
    const float c = qs.trig[2 * q], s = qs.trig[2 * q + 1];
    const float dx = o[0] - e[0], dy = o[1] - e[1];
    xs[0][b] = c * dx + s * dy;
    xs[1][b] = -s * dx + c * dy;
    float phi = std::fmod(o[2] - e[2], kTwoPi);  // as jnp.mod(θ_h − θ, 2π)
    if (phi != 0.0f && phi < 0.0f) phi += kTwoPi;
    xs[2][b] = phi;
    xs[3][b] = e[3];
    if (D == 5) xs[D - 1][b] = o[3];
  }
}

template <int D>
struct Block {
  int64_t first = 0;
  int count = 0;
  alignas(64) float frac[D][kBlock];
  alignas(64) float scale[D][kBlock];
  alignas(64) int32_t row[kBlock];
  alignas(64) int32_t outside[kBlock];
};

// The cells, fractions and gradient scales of queries [first, first + count), and a prefetch
// of their rows. Every loop runs over the whole block, branch-free, so that it vectorises; a
// short last block repeats its last query.
template <int D>
void Locate(const float* __restrict table, const Lattice& g, const Queries& qs, int64_t end, Block<D>* blk) {
  constexpr int kLines = ((1 << D) * 4 + 63) / 64;  // cache lines per row
  alignas(64) float xs[D][kBlock];
  Load<D>(qs, blk->first, end, xs);
  for (int b = 0; b < kBlock; ++b) blk->row[b] = blk->outside[b] = 0;
  for (int i = 0; i < D; ++i) {
    const float n = g.nodes[i], lo = g.lo[i], inv = g.inv_spacing[i];
    const int32_t cells = static_cast<int32_t>(g.cells[i]);
    float* __restrict frac = blk->frac[i];
    float* __restrict scale = blk->scale[i];
    if (g.periodic[i]) {
      for (int b = 0; b < kBlock; ++b) {
        const float raw = (xs[i][b] - lo) * inv;
        const float wrapped = raw - n * std::floor(raw / n);  // floor modulo into [0, n], as jnp.mod
        const bool finite = wrapped == wrapped;                // NaN or ±inf in: NaN out, any cell
        const float p = finite ? wrapped : 0.0f;
        const float c = std::min(static_cast<float>(static_cast<int32_t>(p)), n - 1.0f);
        frac[b] = finite ? p - c : wrapped;
        scale[b] = inv;
        blk->row[b] = blk->row[b] * cells + static_cast<int32_t>(c);
      }
    } else {
      const int32_t far = g.position[i];
      for (int b = 0; b < kBlock; ++b) {
        const float raw = (xs[i][b] - lo) * inv;
        const int32_t inside = static_cast<int32_t>(raw >= 0.0f) & static_cast<int32_t>(raw <= n - 1.0f);
        const float p = std::min(std::max(raw == raw ? raw : 0.0f, 0.0f), n - 1.0f);
        const float c = std::min(static_cast<float>(static_cast<int32_t>(p)), n - 2.0f);
        frac[b] = raw == raw ? p - c : raw;
        // beyond a position axis: far, zero gradient; beyond a speed axis: flat (clamped)
        blk->outside[b] |= far & (1 - inside);
        scale[b] = (inside | far) ? inv : 0.0f;
        blk->row[b] = blk->row[b] * cells + static_cast<int32_t>(c);
      }
    }
  }
  for (int b = 0; b < kBlock; ++b) {
    const float* r = table + static_cast<int64_t>(blk->row[b]) * (1 << D);
    for (int line = 0; line < kLines; ++line) __builtin_prefetch(r + line * 16);
  }
}

template <int D, bool kGrad>
void Fold(const float* __restrict table, const Block<D>& blk, float* __restrict value, float* __restrict grad) {
  constexpr int K = 1 << D;
  alignas(64) float cols[K][kBlock];
  alignas(64) float partial[kGrad ? D : 1][kGrad ? K / 2 : 1][kBlock];
  for (int b = 0; b < kBlock; ++b) {
    const float* r = table + static_cast<int64_t>(blk.row[b]) * K;
    for (int j = 0; j < K; ++j) cols[j][b] = r[j];
  }
  int len = K;
  for (int i = 0; i < D; ++i) {
    const int half = len / 2;
    const float* f = blk.frac[i];
    if (kGrad) {
      // partial[k]: the differences along axis k, folded over the later axes as they come
      for (int k = 0; k < i; ++k) {
        for (int j = 0; j < half; ++j) {
          for (int b = 0; b < kBlock; ++b) partial[k][j][b] += f[b] * (partial[k][j + half][b] - partial[k][j][b]);
        }
      }
      for (int j = 0; j < half; ++j) {
        for (int b = 0; b < kBlock; ++b) partial[i][j][b] = cols[j + half][b] - cols[j][b];
      }
    }
    for (int j = 0; j < half; ++j) {
      for (int b = 0; b < kBlock; ++b) cols[j][b] += f[b] * (cols[j + half][b] - cols[j][b]);
    }
    len = half;
  }
  const int count = blk.count;
  float* vb = value + blk.first;
  for (int b = 0; b < count; ++b) vb[b] = cols[0][b];
  if (kGrad) {
    float* gb = grad + blk.first * D;
    for (int b = 0; b < count; ++b) {
      for (int i = 0; i < D; ++i) gb[b * D + i] = blk.outside[b] ? 0.0f : partial[i][0][b] * blk.scale[i][b];
    }
  }
}

template <int D, bool kGrad>
void Interpolate(const float* table, const Lattice& g, const Queries& qs, float* value, float* grad,
                 int64_t begin, int64_t end) {
  Block<D> blocks[2];
  int current = 0;
  auto locate = [&](Block<D>* blk, int64_t first) {
    blk->first = first;
    blk->count = static_cast<int>(std::min<int64_t>(kBlock, end - first));
    if (blk->count > 0) Locate<D>(table, g, qs, end, blk);
  };
  locate(&blocks[0], begin);
  for (int64_t first = begin; first < end; first += kBlock) {
    locate(&blocks[1 - current], first + kBlock);  // the next block's rows are on their way
    Fold<D, kGrad>(table, blocks[current], value, grad);
    current = 1 - current;
  }
}

template <bool kGrad>
void Dispatch(const float* table, const Lattice& g, const Queries& x, float* value, float* grad,
              int64_t begin, int64_t end) {
  switch (g.dims) {
    case 1: return Interpolate<1, kGrad>(table, g, x, value, grad, begin, end);
    case 2: return Interpolate<2, kGrad>(table, g, x, value, grad, begin, end);
    case 3: return Interpolate<3, kGrad>(table, g, x, value, grad, begin, end);
    case 4: return Interpolate<4, kGrad>(table, g, x, value, grad, begin, end);
    case 5: return Interpolate<5, kGrad>(table, g, x, value, grad, begin, end);
    case 6: return Interpolate<6, kGrad>(table, g, x, value, grad, begin, end);
  }
}

template <bool kGrad>
void Run(const float* table, const Lattice& g, const Queries& x, float* value, float* grad, int64_t n) {
  const int64_t hardware = std::max(1u, std::thread::hardware_concurrency());
  const int64_t threads = std::min<int64_t>(hardware, std::max<int64_t>(1, n / kQueriesPerThread));
  if (threads <= 1) return Dispatch<kGrad>(table, g, x, value, grad, 0, n);
  std::vector<std::thread> workers;
  const int64_t chunk = (n + threads - 1) / threads;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t begin = t * chunk, end = std::min(n, begin + chunk);
    workers.emplace_back([=, &g, &x] { Dispatch<kGrad>(table, g, x, value, grad, begin, end); });
  }
  Dispatch<kGrad>(table, g, x, value, grad, 0, std::min(n, chunk));
  for (auto& worker : workers) worker.join();
}

// The lattice of a (rows, cols) table from its attributes; nullptr if consistent, else why not.
const char* FillLattice(int64_t rows, int64_t cols, int64_t d, const int64_t* shape, const float* lo,
                        const float* inv_spacing, const int64_t* periodic, const int64_t* position, Lattice* g) {
  if (d < 1 || d > kMaxDims) return "multilinear: 1 to 6 axes";
  if (cols != (int64_t{1} << d)) return "multilinear: the table must be (rows, 2^d)";
  g->dims = static_cast<int>(d);
  g->rows = rows;
  int64_t cells = 1;
  for (int64_t i = 0; i < d; ++i) {
    if (shape[i] < 2) return "multilinear: every axis needs >= 2 nodes";
    g->nodes[i] = static_cast<float>(shape[i]);
    g->cells[i] = periodic[i] ? shape[i] : shape[i] - 1;
    g->lo[i] = lo[i];
    g->inv_spacing[i] = inv_spacing[i];
    g->periodic[i] = periodic[i] != 0;
    g->position[i] = position[i] != 0;
    cells *= g->cells[i];
  }
  if (cells != g->rows) return "multilinear: table rows != cells of the lattice";
  if (cells >= (int64_t{1} << 31)) return "multilinear: beyond int32 rows";
  return nullptr;
}

ffi::Error MakeLattice(const ffi::Buffer<ffi::F32>& table, ffi::Span<const int64_t> shape,
                       ffi::Span<const float> lo, ffi::Span<const float> inv_spacing,
                       ffi::Span<const int64_t> periodic, ffi::Span<const int64_t> position, Lattice* g) {
  const int64_t d = static_cast<int64_t>(shape.size());
  if (static_cast<int64_t>(lo.size()) != d || static_cast<int64_t>(inv_spacing.size()) != d ||
      static_cast<int64_t>(periodic.size()) != d || static_cast<int64_t>(position.size()) != d) {
    return ffi::Error::InvalidArgument("multilinear: lattice attributes of inconsistent lengths");
  }
  const auto dims = table.dimensions();
  if (dims.size() != 2) return ffi::Error::InvalidArgument("multilinear: the table must be (rows, 2^d)");
  const char* error = FillLattice(dims[0], dims[1], d, shape.begin(), lo.begin(), inv_spacing.begin(),
                                  periodic.begin(), position.begin(), g);
  return error == nullptr ? ffi::Error::Success() : ffi::Error::InvalidArgument(error);
}

ffi::Error ValueImpl(ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> x, ffi::Span<const int64_t> shape,
                     ffi::Span<const float> lo, ffi::Span<const float> inv_spacing,
                     ffi::Span<const int64_t> periodic, ffi::Span<const int64_t> position,
                     ffi::ResultBuffer<ffi::F32> value) {
  Lattice g;
  if (ffi::Error error = MakeLattice(table, shape, lo, inv_spacing, periodic, position, &g); error.failure()) {
    return error;
  }
  const int64_t n = static_cast<int64_t>(value->element_count());
  if (static_cast<int64_t>(x.element_count()) != n * g.dims) {
    return ffi::Error::InvalidArgument("multilinear: x must be (n, d) for n values");
  }
  Queries qs;
  qs.x = x.typed_data();
  Run<false>(table.typed_data(), g, qs, value->typed_data(), nullptr, n);
  return ffi::Error::Success();
}

ffi::Error ValueAndGradImpl(ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> x, ffi::Span<const int64_t> shape,
                            ffi::Span<const float> lo, ffi::Span<const float> inv_spacing,
                            ffi::Span<const int64_t> periodic, ffi::Span<const int64_t> position,
                            ffi::ResultBuffer<ffi::F32> value, ffi::ResultBuffer<ffi::F32> grad) {
  Lattice g;
  if (ffi::Error error = MakeLattice(table, shape, lo, inv_spacing, periodic, position, &g); error.failure()) {
    return error;
  }
  const int64_t n = static_cast<int64_t>(value->element_count());
  if (static_cast<int64_t>(x.element_count()) != n * g.dims ||
      static_cast<int64_t>(grad->element_count()) != n * g.dims) {
    return ffi::Error::InvalidArgument("multilinear: x and grad must be (n, d) for n values");
  }
  Queries qs;
  qs.x = x.typed_data();
  Run<true>(table.typed_data(), g, qs, value->typed_data(), grad->typed_data(), n);
  return ffi::Error::Success();
}

ffi::Error RelativeValueImpl(ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> ego, ffi::Buffer<ffi::F32> trig,
                             ffi::Buffer<ffi::F32> other, ffi::Span<const int64_t> shape, ffi::Span<const float> lo,
                             ffi::Span<const float> inv_spacing, ffi::Span<const int64_t> periodic,
                             ffi::Span<const int64_t> position, ffi::ResultBuffer<ffi::F32> value) {
  Lattice g;
  if (ffi::Error error = MakeLattice(table, shape, lo, inv_spacing, periodic, position, &g); error.failure()) {
    return error;
  }
  if (g.dims != 4 && g.dims != 5) {
    return ffi::Error::InvalidArgument("multilinear: EV-HV pairs need the 4D or 5D EV-HV game");
  }
  const int64_t n = static_cast<int64_t>(value->element_count());
  const int64_t period = static_cast<int64_t>(other.element_count()) / 4;
  if (static_cast<int64_t>(ego.element_count()) != n * 4 || static_cast<int64_t>(trig.element_count()) != n * 2 ||
      period < 1 || period * 4 != static_cast<int64_t>(other.element_count()) || n % period != 0) {
    return ffi::Error::InvalidArgument("multilinear: need ego (n, 4), trig (n, 2), other (p, 4) with p | n");
  }
  Queries qs;
  qs.ego = ego.typed_data();
  qs.trig = trig.typed_data();
  qs.other = other.typed_data();
  qs.period = period;
  Run<false>(table.typed_data(), g, qs, value->typed_data(), nullptr, n);
  return ffi::Error::Success();
}

}  // namespace

#define LATTICE_ATTRS                               \
  .Attr<ffi::Span<const int64_t>>("shape")          \
      .Attr<ffi::Span<const float>>("lo")           \
      .Attr<ffi::Span<const float>>("inv_spacing")  \
      .Attr<ffi::Span<const int64_t>>("periodic")   \
      .Attr<ffi::Span<const int64_t>>("position")

XLA_FFI_DEFINE_HANDLER_SYMBOL(MultilinearValue, ValueImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>() LATTICE_ATTRS
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(MultilinearValueAndGrad, ValueAndGradImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>() LATTICE_ATTRS
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(MultilinearRelativeValue, RelativeValueImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>() LATTICE_ATTRS
                                  .Ret<ffi::Buffer<ffi::F32>>());

// ---------------------------------------------------------------------------------------------
// The CBVF-QP shield's constraint terms, for a control loop: a plain C function that
// shield/native.py calls through ctypes, so that one call of the filter costs no XLA dispatch.
// It computes what shield/filter.py's _constraint_terms computes in JAX (the tests compare
// them), in double precision around the float32 tables: relative states, the value and
// gradient queries, the Lie derivatives of shield/relative.py's games and the closed-form
// disturbance minimum.

extern "C" {

// One value function's table and lattice (mirrors shield/native.py's _CLattice).
struct DualshieldLattice {
  const float* table;
  int64_t rows;
  int64_t cols;
  int64_t dims;
  int64_t shape[kMaxDims];
  float lo[kMaxDims];
  float inv_spacing[kMaxDims];
  int64_t periodic[kMaxDims];
  int64_t position[kMaxDims];
};

// Rows ``[V, L_GA V (w), L_GA V (a), L_f0 V + min_{u_h} L_GB V u_h, index]`` of ``out``
// ((n_hv + n_nearest) x 5, row-major): one per HV of ``hvs`` (n_hv x 4), then one per each of
// the ``n_nearest`` posts of ``posts`` (n_posts x 2) nearest the EV centre, nearest first (ties:
// lower index first). ``ego`` is [px, py, theta, v]; ``hv_box`` the HV control box
// [w_min, a_min, w_max, a_max]. Returns nullptr, or why the inputs are inconsistent.
const char* dualshield_filter_terms(const DualshieldLattice* hv, const DualshieldLattice* post,
                                    const double* hv_box, const double* ego, const double* hvs,
                                    int64_t n_hv, const double* posts, int64_t n_posts,
                                    int64_t n_nearest, double* out) {
  Lattice hv_lattice, post_lattice;
  if (const char* e = FillLattice(hv->rows, hv->cols, hv->dims, hv->shape, hv->lo, hv->inv_spacing,
                                  hv->periodic, hv->position, &hv_lattice)) {
    return e;
  }
  if (const char* e = FillLattice(post->rows, post->cols, post->dims, post->shape, post->lo,
                                  post->inv_spacing, post->periodic, post->position, &post_lattice)) {
    return e;
  }
  if (hv_lattice.dims != 5 || post_lattice.dims != 3) return "filter terms: need the 5D HV and 3D post games";
  if (n_hv < 0 || n_nearest < 0 || n_nearest > n_posts) return "filter terms: bad counts";
  const double c = std::cos(ego[2]), s = std::sin(ego[2]), v = ego[3];
  const double two_pi = 6.283185307179586476925;
  std::vector<float> xs(5 * std::max<int64_t>(n_hv, n_nearest)), value(std::max<int64_t>(n_hv, n_nearest)),
      grad(xs.size());
  std::vector<double> rel(xs.size());
  Queries qs;
  qs.x = xs.data();
  if (n_hv > 0) {
    for (int64_t k = 0; k < n_hv; ++k) {
      const double* h = hvs + 4 * k;
      const double dx = h[0] - ego[0], dy = h[1] - ego[1];
      double phi = std::fmod(h[2] - ego[2], two_pi);
      if (phi < 0.0) phi += two_pi;
      const double x[5] = {c * dx + s * dy, -s * dx + c * dy, phi, v, h[3]};
      for (int i = 0; i < 5; ++i) rel[5 * k + i] = x[i], xs[5 * k + i] = static_cast<float>(x[i]);
    }
    Interpolate<5, true>(hv->table, hv_lattice, qs, value.data(), grad.data(), 0, n_hv);
    const double mid[2] = {(hv_box[0] + hv_box[2]) / 2, (hv_box[1] + hv_box[3]) / 2};
    const double half[2] = {(hv_box[2] - hv_box[0]) / 2, (hv_box[3] - hv_box[1]) / 2};
    for (int64_t k = 0; k < n_hv; ++k) {
      const double* x = &rel[5 * k];
      const float* g = &grad[5 * k];
      // f0 = [-v + v_h cos phi, v_h sin phi, 0, 0, 0]; G_A = [[py, 0], [-px, 0], [-1, 0], [0, 1], [0, 0]];
      // G_B = [[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]]
      const double lf0 = g[0] * (-x[3] + x[4] * std::cos(x[2])) + g[1] * x[4] * std::sin(x[2]);
      const double lgb[2] = {g[2], g[4]};
      double dmin = 0.0;
      for (int j = 0; j < 2; ++j) dmin += lgb[j] * mid[j] - std::abs(lgb[j]) * half[j];
      double* row = out + 5 * k;
      row[0] = value[k];
      row[1] = g[0] * x[1] - g[1] * x[0] - g[2];
      row[2] = g[3];
      row[3] = lf0 + dmin;
      row[4] = static_cast<double>(k);
    }
  }
  if (n_nearest > 0) {
    std::vector<std::pair<double, int64_t>> by_distance(n_posts);
    for (int64_t j = 0; j < n_posts; ++j) {
      const double dx = posts[2 * j] - ego[0], dy = posts[2 * j + 1] - ego[1];
      by_distance[j] = {dx * dx + dy * dy, j};
    }
    std::partial_sort(by_distance.begin(), by_distance.begin() + n_nearest, by_distance.end());
    for (int64_t k = 0; k < n_nearest; ++k) {
      const double* p = posts + 2 * by_distance[k].second;
      const double dx = p[0] - ego[0], dy = p[1] - ego[1];
      const double x[3] = {c * dx + s * dy, -s * dx + c * dy, v};
      for (int i = 0; i < 3; ++i) rel[3 * k + i] = x[i], xs[3 * k + i] = static_cast<float>(x[i]);
    }
    Interpolate<3, true>(post->table, post_lattice, qs, value.data(), grad.data(), 0, n_nearest);
    for (int64_t k = 0; k < n_nearest; ++k) {
      const double* x = &rel[3 * k];
      const float* g = &grad[3 * k];
      // f0 = [-v, 0, 0]; G_A = [[py, 0], [-px, 0], [0, 1]]; a post does not move
      double* row = out + 5 * (n_hv + k);
      row[0] = value[k];
      row[1] = g[0] * x[1] - g[1] * x[0];
      row[2] = g[2];
      row[3] = -x[2] * g[0];
      row[4] = static_cast<double>(by_distance[k].second);
    }
  }
  return nullptr;
}

}  // extern "C"
