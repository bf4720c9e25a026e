// Exact minimiser of a tiny strictly convex QP by active sets: the native twin of
// shield/small_qp.py (the CBVF-QP's polish), called through ctypes by shield/native.py.
//
//   min ½ zᵀ diag(h) z + qᵀ z   s.t.   A z ≥ b      (n ≤ 4 variables, m ≤ 32 rows)
//
// A set S of rows gives the equality-constrained minimiser (null-space method, so that the
// primal answer never comes out of a cancellation of the huge multipliers c_ε makes); it is the
// QP's minimiser iff it is feasible and its multipliers are ≥ 0 (within the tolerances of
// small_qp.py). The caller's hint (PIQP's active set) is tried first, then every set of at most
// n rows. The arithmetic follows small_qp.py step for step; the tests compare the two.

#include <cmath>
#include <cstdint>
#include <utility>

namespace {

constexpr int kMaxVars = 4;
constexpr int kMaxRows = 32;
constexpr double kFeasibilityTol = 1e-9;  // small_qp.FEASIBILITY_TOL
constexpr double kDualTol = 1e-7;         // small_qp.DUAL_TOL

// Solve the k x k system m x = r by Gaussian elimination with partial pivoting (small_qp._gauss_solve).
bool GaussSolve(int k, double m[kMaxVars][kMaxVars + 1], double* x) {
  double size = 0.0;
  for (int i = 0; i < k; ++i)
    for (int j = 0; j < k; ++j) size = std::fmax(size, std::fabs(m[i][j]));
  if (size == 0.0) return false;
  for (int col = 0; col < k; ++col) {
    int pivot = col;
    for (int i = col + 1; i < k; ++i)
      if (std::fabs(m[i][col]) > std::fabs(m[pivot][col])) pivot = i;
    if (std::fabs(m[pivot][col]) <= 1e-13 * size) return false;
    for (int j = 0; j <= k; ++j) std::swap(m[col][j], m[pivot][j]);
    for (int i = col + 1; i < k; ++i) {
      const double f = m[i][col] / m[col][col];
      if (f != 0.0)
        for (int j = col; j <= k; ++j) m[i][j] -= f * m[col][j];
    }
  }
  for (int i = k - 1; i >= 0; --i) {
    double s = 0.0;
    for (int j = i + 1; j < k; ++j) s += m[i][j] * x[j];
    x[i] = (m[i][k] - s) / m[i][i];
  }
  return true;
}

// Minimiser z and multipliers lam of the QP with the rows ``set`` (k of them) held as equalities
// (small_qp.equality_qp). False if the set is (numerically) dependent.
bool EqualityQP(int n, const double* h, const double* q, const double* a, const double* b, const int* set, int k,
                double* z, double* lam) {
  if (k > n) return false;
  double m[kMaxVars][kMaxVars], r[kMaxVars];
  int pivots[kMaxVars];
  bool is_pivot[kMaxVars] = {false, false, false, false};
  double size = 0.0;
  for (int i = 0; i < k; ++i) {
    for (int j = 0; j < n; ++j) m[i][j] = a[set[i] * n + j], size = std::fmax(size, std::fabs(m[i][j]));
    r[i] = b[set[i]];
  }
  // reduced row echelon form with complete pivoting (small_qp._rref)
  for (int i = 0; i < k; ++i) {
    double best = 0.0;
    int bi = -1, bj = -1;
    for (int ii = i; ii < k; ++ii)
      for (int j = 0; j < n; ++j)
        if (!is_pivot[j] && std::fabs(m[ii][j]) > best) best = std::fabs(m[ii][j]), bi = ii, bj = j;
    if (best <= 1e-12 * size) return false;
    for (int j = 0; j < n; ++j) std::swap(m[i][j], m[bi][j]);
    std::swap(r[i], r[bi]);
    const double p = m[i][bj];
    for (int j = 0; j < n; ++j) m[i][j] /= p;
    r[i] /= p;
    for (int ii = 0; ii < k; ++ii) {
      if (ii == i || m[ii][bj] == 0.0) continue;
      const double f = m[ii][bj];
      for (int j = 0; j < n; ++j) m[ii][j] -= f * m[i][j];
      r[ii] -= f * r[i];
    }
    pivots[i] = bj;
    is_pivot[bj] = true;
  }
  double zp[kMaxVars] = {0.0, 0.0, 0.0, 0.0};
  for (int i = 0; i < k; ++i) zp[pivots[i]] = r[i];
  // one null vector per free column: e_f − Σ_i m[i][f] e_{pivot_i}
  double basis[kMaxVars][kMaxVars];
  int free = 0;
  for (int f = 0; f < n; ++f) {
    if (is_pivot[f]) continue;
    for (int j = 0; j < n; ++j) basis[free][j] = 0.0;
    basis[free][f] = 1.0;
    for (int i = 0; i < k; ++i) basis[free][pivots[i]] = -m[i][f];
    ++free;
  }
  for (int j = 0; j < n; ++j) z[j] = zp[j];
  if (free > 0) {
    double red[kMaxVars][kMaxVars + 1], y[kMaxVars];
    for (int u = 0; u < free; ++u) {
      for (int v = 0; v < free; ++v) {
        double s = 0.0;
        for (int j = 0; j < n; ++j) s += basis[u][j] * h[j] * basis[v][j];
        red[u][v] = s;
      }
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += basis[u][j] * (h[j] * zp[j] + q[j]);
      red[u][free] = -s;
    }
    if (!GaussSolve(free, red, y)) return false;
    for (int c = 0; c < free; ++c)
      for (int j = 0; j < n; ++j) z[j] += y[c] * basis[c][j];
  }
  if (k > 0) {  // a_sᵀ λ = diag(h) z + q, by the normal equations
    double gram[kMaxVars][kMaxVars + 1], grad[kMaxVars];
    for (int j = 0; j < n; ++j) grad[j] = h[j] * z[j] + q[j];
    for (int i = 0; i < k; ++i) {
      const double* ri = a + set[i] * n;
      double s = 0.0;
      for (int l = 0; l < k; ++l) {
        const double* rl = a + set[l] * n;
        double g = 0.0;
        for (int j = 0; j < n; ++j) g += ri[j] * rl[j];
        gram[i][l] = g;
      }
      for (int j = 0; j < n; ++j) s += ri[j] * grad[j];
      gram[i][k] = s;
    }
    if (!GaussSolve(k, gram, lam)) return false;
  }
  for (int j = 0; j < n; ++j)
    if (!std::isfinite(z[j])) return false;
  for (int i = 0; i < k; ++i)
    if (!std::isfinite(lam[i])) return false;
  return true;
}

// Whether the minimiser of ``set`` passes the KKT check (small_qp._verified); its z if so.
bool Verified(int n, int m, const double* h, const double* q, const double* a, const double* b, const int* set, int k,
              double* z) {
  double lam[kMaxVars];
  if (!EqualityQP(n, h, q, a, b, set, k, z, lam)) return false;
  for (int i = 0; i < m; ++i) {
    double az = 0.0, scale = 1.0 + std::fabs(b[i]);
    for (int j = 0; j < n; ++j) az += a[i * n + j] * z[j], scale += std::fabs(a[i * n + j]) * std::fabs(z[j]);
    if (b[i] - az > kFeasibilityTol * scale) return false;
  }
  for (int i = 0; i < k; ++i) {
    // a multiplier's natural size: that of the stationarity terms of the variables its row touches
    double scale = INFINITY;
    for (int j = 0; j < n; ++j) {
      const double coefficient = std::fabs(a[set[i] * n + j]);
      if (coefficient > 0.0) scale = std::fmin(scale, (1.0 + std::fabs(h[j] * z[j]) + std::fabs(q[j])) / coefficient);
    }
    if (lam[i] < -kDualTol * scale) return false;
  }
  return true;
}

}  // namespace

extern "C" {

// The exact minimiser ``z (n)`` of the QP above: tries the ``n_hint`` rows of ``hint`` first,
// then every set of at most n rows in lexicographic order (small_qp.solve_by_enumeration).
// Returns 1 if the hint was the active set, 2 if the enumeration found it, 0 if nothing passed
// the check (an infeasible or singular QP), -1 for sizes beyond the limits.
int dualshield_small_qp(int n, int m, const double* h, const double* q, const double* a, const double* b,
                        const int* hint, int n_hint, double* z) {
  if (n < 1 || n > kMaxVars || m < 0 || m > kMaxRows || n_hint < 0) return -1;
  if (n_hint <= n && Verified(n, m, h, q, a, b, hint, n_hint, z)) return 1;
  int set[kMaxVars];
  for (int k = 0; k <= n && k <= m; ++k) {
    for (int i = 0; i < k; ++i) set[i] = i;
    while (true) {
      if (Verified(n, m, h, q, a, b, set, k, z)) return 2;
      int i = k - 1;  // the next combination of k of the m rows
      while (i >= 0 && set[i] == m - k + i) --i;
      if (i < 0) break;
      ++set[i];
      for (int j = i + 1; j < k; ++j) set[j] = set[j - 1] + 1;
    }
  }
  return 0;
}

}  // extern "C"
