// Multilinear interpolation of a packed lattice table, as an XLA FFI custom call on the CPU.
//
// The table holds one row per cell of a regular lattice: the cell's 2^D corner values, first
// axis most significant. Per query: the cell and the fractions of every axis, one contiguous
// row of 2^D floats, and the fold one axis at a time, with the partial derivatives folded
// alongside. Each axis is described by flags only (periodic; clamped with a zero gradient
// component; or a "position" axis, beyond which the whole gradient is zero), so the kernel
// knows nothing of the games whose states it is given. XLA's CPU gather recomputes a query's
// index arithmetic for every gathered scalar and cannot keep the fold's intermediates between
// the value and the gradient's components; this loop does each once
// (docs/value_functions.md, "Native kernel"). Compiled and loaded by shield/values/native.py.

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
  bool position[kMaxDims];  // beyond the lattice on this axis: the whole gradient is zero
  int64_t rows;
};

// Queries go in blocks of kBlock, every step a loop over the block that the compiler
// vectorises. A table far larger than the caches is read at random, so the loop is pipelined:
// while one block is folded, the rows of the next are already located and being prefetched.
constexpr int kBlock = 64;

// Copies the states of queries [first, first + kBlock) into per-axis columns; beyond ``end``
// (a short last block) it repeats the last query.
template <int D>
void Load(const float* x, int64_t first, int64_t end, float (*xs)[kBlock]) {
  for (int b = 0; b < kBlock; ++b) {
    const float* xq = x + std::min(first + b, end - 1) * D;
    for (int i = 0; i < D; ++i) xs[i][b] = xq[i];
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
void Locate(const float* __restrict table, const Lattice& g, const float* x, int64_t end, Block<D>* blk) {
  constexpr int kLines = ((1 << D) * 4 + 63) / 64;  // cache lines per row
  alignas(64) float xs[D][kBlock];
  Load<D>(x, blk->first, end, xs);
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
        // beyond a position axis: zero gradient; beyond another axis: clamped, zero on that axis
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
void Interpolate(const float* table, const Lattice& g, const float* x, float* value, float* grad,
                 int64_t begin, int64_t end) {
  Block<D> blocks[2];
  int current = 0;
  auto locate = [&](Block<D>* blk, int64_t first) {
    blk->first = first;
    blk->count = static_cast<int>(std::min<int64_t>(kBlock, end - first));
    if (blk->count > 0) Locate<D>(table, g, x, end, blk);
  };
  locate(&blocks[0], begin);
  for (int64_t first = begin; first < end; first += kBlock) {
    locate(&blocks[1 - current], first + kBlock);  // the next block's rows are on their way
    Fold<D, kGrad>(table, blocks[current], value, grad);
    current = 1 - current;
  }
}

template <bool kGrad>
void Dispatch(const float* table, const Lattice& g, const float* x, float* value, float* grad,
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
void Run(const float* table, const Lattice& g, const float* x, float* value, float* grad, int64_t n) {
  const int64_t hardware = std::max(1u, std::thread::hardware_concurrency());
  const int64_t threads = std::min<int64_t>(hardware, std::max<int64_t>(1, n / kQueriesPerThread));
  if (threads <= 1) return Dispatch<kGrad>(table, g, x, value, grad, 0, n);
  std::vector<std::thread> workers;
  const int64_t chunk = (n + threads - 1) / threads;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t begin = t * chunk, end = std::min(n, begin + chunk);
    workers.emplace_back([=, &g] { Dispatch<kGrad>(table, g, x, value, grad, begin, end); });
  }
  Dispatch<kGrad>(table, g, x, value, grad, 0, std::min(n, chunk));
  for (auto& worker : workers) worker.join();
}

// The lattice of a (rows, 2^d) table from the call's attributes.
ffi::Error MakeLattice(const ffi::Buffer<ffi::F32>& table, ffi::Span<const int64_t> shape,
                       ffi::Span<const float> lo, ffi::Span<const float> inv_spacing,
                       ffi::Span<const int64_t> periodic, ffi::Span<const int64_t> position, Lattice* g) {
  const int64_t d = static_cast<int64_t>(shape.size());
  if (static_cast<int64_t>(lo.size()) != d || static_cast<int64_t>(inv_spacing.size()) != d ||
      static_cast<int64_t>(periodic.size()) != d || static_cast<int64_t>(position.size()) != d) {
    return ffi::Error::InvalidArgument("multilinear: lattice attributes of inconsistent lengths");
  }
  if (d < 1 || d > kMaxDims) return ffi::Error::InvalidArgument("multilinear: 1 to 6 axes");
  const auto dims = table.dimensions();
  if (dims.size() != 2 || dims[1] != (int64_t{1} << d)) {
    return ffi::Error::InvalidArgument("multilinear: the table must be (rows, 2^d)");
  }
  g->dims = static_cast<int>(d);
  g->rows = dims[0];
  int64_t cells = 1;
  for (int64_t i = 0; i < d; ++i) {
    if (shape[i] < 2) return ffi::Error::InvalidArgument("multilinear: every axis needs >= 2 nodes");
    g->nodes[i] = static_cast<float>(shape[i]);
    g->cells[i] = periodic[i] ? shape[i] : shape[i] - 1;
    g->lo[i] = lo[i];
    g->inv_spacing[i] = inv_spacing[i];
    g->periodic[i] = periodic[i] != 0;
    g->position[i] = position[i] != 0;
    cells *= g->cells[i];
  }
  if (cells != g->rows) return ffi::Error::InvalidArgument("multilinear: table rows != cells of the lattice");
  if (cells >= (int64_t{1} << 31)) return ffi::Error::InvalidArgument("multilinear: beyond int32 rows");
  return ffi::Error::Success();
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
  Run<false>(table.typed_data(), g, x.typed_data(), value->typed_data(), nullptr, n);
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
  Run<true>(table.typed_data(), g, x.typed_data(), value->typed_data(), grad->typed_data(), n);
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
