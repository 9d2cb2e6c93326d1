// Fused inference kernels for TD-MPC2's MLPs (swaap.worldmodels.tdmpc2.fused).
//
// After each hidden Linear, eager PyTorch makes six or more passes over the activations
// (LayerNorm, its affine, then exp / add / square / add / divide for Mish), and each pass reads
// and writes memory. These kernels do LayerNorm + affine + Mish (or + SimNorm) in one pass per
// row, in place, while the row is in L1. They are inference only (no autograd) and float32 only.
// Rows run in parallel on ATen's intra-op thread pool, so the count set by
// torch.set_num_threads applies. Build flags: -O3 -march=native -ffast-math. The last two let
// gcc vectorise the row reductions and the exp through glibc's libmvec.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

// exp's argument is clamped here. For x > 20, mish(x) = x - x / d with d > e^40 / 2, which is x
// in float32. The clamp keeps the exp finite, because -ffast-math assumes there are no infs.
constexpr float kExpMax = 20.0f;

// mish(x) = x tanh(softplus(x)) = x - x / d, d = ((1 + e^x)^2 + 1) / 2 (swaap's eager form).
inline float mish1(float x) {
  const float p = 1.0f + std::exp(std::min(x, kExpMax));
  return x - x / ((p * p + 1.0f) * 0.5f);
}

// mish'(x) = tanh(sp) + x sigmoid(x) (1 - tanh(sp)^2), sp = softplus(x). With n = e^x:
// tanh(sp) = n (n + 2) / (n (n + 2) + 2) and sigmoid(x) = n / (1 + n), one exp.
inline float mish_grad1(float x) {
  const float n = std::exp(std::min(x, kExpMax));
  const float m = n * (n + 2.0f);
  const float tsp = m / (m + 2.0f);
  return tsp + x * (n / (1.0f + n)) * (1.0f - tsp * tsp);
}

// mean and 1 / sqrt(var + eps) of one row (biased variance, as torch's LayerNorm).
inline void row_stats(const float* __restrict y, int64_t n, float eps, float& mean, float& rstd) {
  float s = 0.0f;
  for (int64_t j = 0; j < n; ++j) s += y[j];
  const float m = s / static_cast<float>(n);
  float v = 0.0f;
  for (int64_t j = 0; j < n; ++j) {
    const float d = y[j] - m;
    v += d * d;
  }
  mean = m;
  rstd = 1.0f / std::sqrt(v / static_cast<float>(n) + eps);
}

// LayerNorm of one row followed by the affine w, b; written to y.
// pre (may be null) is the Linear's bias, added to the row first: the GEMM then runs without
// its bias, and no pass is spent copying the bias into the output.
inline void layer_norm_affine(float* __restrict y, int64_t n, const float* __restrict w,
                              const float* __restrict b, float eps,
                              const float* __restrict pre = nullptr) {
  if (pre != nullptr) {
    for (int64_t j = 0; j < n; ++j) y[j] += pre[j];
  }
  float mean, rstd;
  row_stats(y, n, eps, mean, rstd);
  for (int64_t j = 0; j < n; ++j) y[j] = (y[j] - mean) * rstd * w[j] + b[j];
}

inline void mish_row(float* __restrict y, int64_t n) {
  for (int64_t j = 0; j < n; ++j) y[j] = mish1(y[j]);
}

// softmax over consecutive groups of g features (SimNorm).
inline void simnorm_row(float* __restrict y, int64_t n, int64_t g) {
  for (int64_t k = 0; k < n; k += g) {
    float* __restrict q = y + k;
    float m = q[0];
    for (int64_t j = 1; j < g; ++j) m = std::max(m, q[j]);
    float s = 0.0f;
    for (int64_t j = 0; j < g; ++j) {
      q[j] = std::exp(q[j] - m);
      s += q[j];
    }
    const float inv = 1.0f / s;
    for (int64_t j = 0; j < g; ++j) q[j] *= inv;
  }
}

void check(const torch::Tensor& y, const torch::Tensor& w, const torch::Tensor& b,
           int64_t rows_per_head) {
  TORCH_CHECK(y.device().is_cpu() && y.scalar_type() == torch::kFloat32 && y.is_contiguous(),
              "fused kernels need a contiguous float32 CPU tensor");
  TORCH_CHECK(w.is_contiguous() && b.is_contiguous() && w.scalar_type() == torch::kFloat32 &&
                  b.scalar_type() == torch::kFloat32,
              "fused kernels need contiguous float32 LayerNorm parameters");
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  TORCH_CHECK(rows_per_head >= 1 && rows % rows_per_head == 0, "rows_per_head must divide rows");
  TORCH_CHECK(w.numel() == b.numel() && w.numel() == (rows / rows_per_head) * n,
              "LayerNorm parameters must be (heads, features)");
}

// The Linear bias to add before LayerNorm: null for an empty tensor, else (heads, n) like w.
const float* pre_bias_ptr(const torch::Tensor& pre, const torch::Tensor& w) {
  if (pre.numel() == 0) return nullptr;
  TORCH_CHECK(pre.is_contiguous() && pre.scalar_type() == torch::kFloat32 &&
                  pre.numel() == w.numel(),
              "the pre-LayerNorm bias must be a contiguous float32 (heads, features) tensor");
  return pre.data_ptr<float>();
}

// y (rows, n) <- mish(LayerNorm(y + pre[h]) * w[h] + b[h]), h = row / rows_per_head (one head:
// w (n,)); pre may be empty (no bias to add).
torch::Tensor ln_mish_(torch::Tensor y, torch::Tensor pre, torch::Tensor w, torch::Tensor b,
                       double eps, int64_t rows_per_head) {
  check(y, w, b, rows_per_head);
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  float* yp = y.data_ptr<float>();
  const float* pp = pre_bias_ptr(pre, w);
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t h = r / rows_per_head;
      float* row = yp + r * n;
      layer_norm_affine(row, n, wp + h * n, bp + h * n, e, pp ? pp + h * n : nullptr);
      mish_row(row, n);
    }
  });
  return y;
}

// y (rows, n) <- SimNorm_g(LayerNorm(y + pre) * w + b); pre may be empty.
torch::Tensor ln_simnorm_(torch::Tensor y, torch::Tensor pre, torch::Tensor w, torch::Tensor b,
                          double eps, int64_t group) {
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  check(y, w, b, rows);
  TORCH_CHECK(group >= 1 && n % group == 0, "SimNorm group must divide the features");
  float* yp = y.data_ptr<float>();
  const float* pp = pre_bias_ptr(pre, w);
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      float* row = yp + r * n;
      layer_norm_affine(row, n, wp, bp, e, pp);
      simnorm_row(row, n, group);
    }
  });
  return y;
}

void check_pointwise(const torch::Tensor& t) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous(),
              "fused kernels need a contiguous float32 CPU tensor");
}

// mish(x), out of place (the forward of training, where x is kept for the backward).
torch::Tensor mish(torch::Tensor x) {
  check_pointwise(x);
  auto y = torch::empty_like(x);
  const float* xp = x.data_ptr<float>();
  float* yp = y.data_ptr<float>();
  at::parallel_for(0, x.numel(), 4096, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) yp[i] = mish1(xp[i]);
  });
  return y;
}

// grad * mish'(x).
torch::Tensor mish_backward(torch::Tensor grad, torch::Tensor x) {
  check_pointwise(grad);
  check_pointwise(x);
  TORCH_CHECK(grad.numel() == x.numel(), "grad and x must have the same size");
  auto out = torch::empty_like(x);
  const float* gp = grad.data_ptr<float>();
  const float* xp = x.data_ptr<float>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, x.numel(), 4096, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) op[i] = gp[i] * mish_grad1(xp[i]);
  });
  return out;
}

// Training forward: out = mish(xhat * w[h] + b[h]) with xhat = LayerNorm(y) (no affine), and
// xhat and rstd = 1 / sqrt(var + eps) per row, which the backward needs.
std::vector<torch::Tensor> ln_mish_fwd(torch::Tensor y, torch::Tensor w, torch::Tensor b,
                                       double eps, int64_t rows_per_head) {
  check(y, w, b, rows_per_head);
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  auto out = torch::empty_like(y);
  auto xhat = torch::empty_like(y);
  auto rstd = torch::empty({rows}, y.options());
  const float* yp = y.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  float* op = out.data_ptr<float>();
  float* xp = xhat.data_ptr<float>();
  float* rp = rstd.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const float* __restrict yr = yp + r * n;
      float* __restrict xr = xp + r * n;
      float* __restrict orow = op + r * n;
      const float* __restrict wr = wp + (r / rows_per_head) * n;
      const float* __restrict br = bp + (r / rows_per_head) * n;
      float mean, rs;
      row_stats(yr, n, e, mean, rs);
      rp[r] = rs;
      for (int64_t j = 0; j < n; ++j) {
        const float xh = (yr[j] - mean) * rs;
        xr[j] = xh;
        orow[j] = mish1(xh * wr[j] + br[j]);
      }
    }
  });
  return {out, xhat, rstd};
}

// Training backward of ln_mish_fwd: (dy, dw, db) from the output gradient g. With
// v = xhat * w + b and dv = g * mish'(v): dw = sum_rows dv * xhat, db = sum_rows dv, and
// dy = rstd * (dxh - mean(dxh) - xhat * mean(dxh * xhat)) with dxh = dv * w. The sums over rows
// are made per thread and added at the end.
std::vector<torch::Tensor> ln_mish_bwd(torch::Tensor g, torch::Tensor xhat, torch::Tensor rstd,
                                       torch::Tensor w, torch::Tensor b, int64_t rows_per_head) {
  check_pointwise(g);
  check_pointwise(xhat);
  check(xhat, w, b, rows_per_head);
  const int64_t n = xhat.size(-1);
  const int64_t rows = xhat.numel() / std::max<int64_t>(n, 1);
  const int64_t heads = rows / rows_per_head;
  const int64_t threads = at::get_num_threads();
  auto dy = torch::empty_like(xhat);
  auto dw_part = torch::zeros({threads, heads, n}, xhat.options());
  auto db_part = torch::zeros({threads, heads, n}, xhat.options());
  const float* gp = g.data_ptr<float>();
  const float* xp = xhat.data_ptr<float>();
  const float* rp = rstd.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  float* dp = dy.data_ptr<float>();
  float* dwp = dw_part.data_ptr<float>();
  float* dbp = db_part.data_ptr<float>();
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    // local copies: gcc does not vectorise loops that read captured references after stores
    const int64_t nn = n, rph = rows_per_head, hh = heads;
    const int64_t tid = std::min<int64_t>(at::get_thread_num(), threads - 1);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t h = r / rph;
      const float* __restrict gr = gp + r * nn;
      const float* __restrict xr = xp + r * nn;
      const float* __restrict wr = wp + h * nn;
      const float* __restrict br = bp + h * nn;
      float* __restrict dr = dp + r * nn;
      float* __restrict dwr = dwp + (tid * hh + h) * nn;
      float* __restrict dbr = dbp + (tid * hh + h) * nn;
      // dv = g * mish'(v), v = xhat * w + b (kept in dr for the next loops)
      for (int64_t j = 0; j < nn; ++j) dr[j] = gr[j] * mish_grad1(xr[j] * wr[j] + br[j]);
      for (int64_t j = 0; j < nn; ++j) {
        dwr[j] += dr[j] * xr[j];
        dbr[j] += dr[j];
      }
      float s1 = 0.0f, s2 = 0.0f;
      for (int64_t j = 0; j < nn; ++j) {
        const float dxh = dr[j] * wr[j];
        dr[j] = dxh;
        s1 += dxh;
        s2 += dxh * xr[j];
      }
      const float m1 = s1 / static_cast<float>(nn);
      const float m2 = s2 / static_cast<float>(nn);
      const float rs = rp[r];
      for (int64_t j = 0; j < nn; ++j) dr[j] = rs * (dr[j] - m1 - xr[j] * m2);
    }
  });
  return {dy, dw_part.sum(0).view_as(w), db_part.sum(0).view_as(b)};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("ln_mish_", &ln_mish_, "in place: mish(LayerNorm(y) * w + b), per-head parameters");
  m.def("ln_simnorm_", &ln_simnorm_, "in place: SimNorm(LayerNorm(y) * w + b)");
  m.def("mish", &mish, "mish(x)");
  m.def("ln_mish_fwd", &ln_mish_fwd, "training forward: (mish(LN(y) * w + b), xhat, rstd)");
  m.def("ln_mish_bwd", &ln_mish_bwd, "training backward of ln_mish_fwd: (dy, dw, db)");
  m.def("mish_backward", &mish_backward, "grad * mish'(x)");
}
