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

namespace {

// exp's argument is clamped here. For x > 20, mish(x) = x - x / d with d > e^40 / 2, which is x
// in float32. The clamp keeps the exp finite, because -ffast-math assumes there are no infs.
constexpr float kExpMax = 20.0f;

// LayerNorm of one row (biased variance, as torch) followed by the affine w, b; written to y.
inline void layer_norm_affine(float* __restrict y, int64_t n, const float* __restrict w,
                              const float* __restrict b, float eps) {
  float s = 0.0f;
  for (int64_t j = 0; j < n; ++j) s += y[j];
  const float mean = s / static_cast<float>(n);
  float v = 0.0f;
  for (int64_t j = 0; j < n; ++j) {
    const float d = y[j] - mean;
    v += d * d;
  }
  const float rstd = 1.0f / std::sqrt(v / static_cast<float>(n) + eps);
  for (int64_t j = 0; j < n; ++j) y[j] = (y[j] - mean) * rstd * w[j] + b[j];
}

// mish(x) = x tanh(softplus(x)) = x - x / d, d = ((1 + e^x)^2 + 1) / 2 (swaap's eager form).
inline void mish_row(float* __restrict y, int64_t n) {
  for (int64_t j = 0; j < n; ++j) {
    const float x = y[j];
    const float e = std::exp(std::min(x, kExpMax));
    const float p = 1.0f + e;
    const float d = (p * p + 1.0f) * 0.5f;
    y[j] = x - x / d;
  }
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

// y (rows, n) <- mish(LayerNorm(y) * w[h] + b[h]), h = row / rows_per_head (one head: w (n,)).
torch::Tensor ln_mish_(torch::Tensor y, torch::Tensor w, torch::Tensor b, double eps,
                       int64_t rows_per_head) {
  check(y, w, b, rows_per_head);
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  float* yp = y.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t h = r / rows_per_head;
      float* row = yp + r * n;
      layer_norm_affine(row, n, wp + h * n, bp + h * n, e);
      mish_row(row, n);
    }
  });
  return y;
}

// y (rows, n) <- SimNorm_g(LayerNorm(y) * w + b).
torch::Tensor ln_simnorm_(torch::Tensor y, torch::Tensor w, torch::Tensor b, double eps,
                          int64_t group) {
  const int64_t n = y.size(-1);
  const int64_t rows = y.numel() / std::max<int64_t>(n, 1);
  check(y, w, b, rows);
  TORCH_CHECK(group >= 1 && n % group == 0, "SimNorm group must divide the features");
  float* yp = y.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      float* row = yp + r * n;
      layer_norm_affine(row, n, wp, bp, e);
      simnorm_row(row, n, group);
    }
  });
  return y;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("ln_mish_", &ln_mish_, "in place: mish(LayerNorm(y) * w + b), per-head parameters");
  m.def("ln_simnorm_", &ln_simnorm_, "in place: SimNorm(LayerNorm(y) * w + b)");
}
