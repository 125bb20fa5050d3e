// A-LIX's batch-shared bilinear shift, fused: one pass forward, one pass backward (CPU).
//
// x is (N, H, W, C), contiguous: the NHWC view of a channels_last map (C channels innermost), or an
// NCHW map viewed as (B·C, H, W, 1). With k = ⌊δ⌋ and f = δ − k per axis (host scalars), and the
// index clamped to the map (the replicate border):
//
//   out[n, h, w, c] = (1 − f_h)·[(1 − f_w)·x[h₀, w₀] + f_w·x[h₀, w₁]] + f_h·[(1 − f_w)·x[h₁, w₀] + f_w·x[h₁, w₁]]
//   h₀ = clamp(h + k_h), h₁ = clamp(h + k_h + 1), and the same along w.
//
// The backward is the adjoint: each output's gradient goes to its four taps with the same weights,
// accumulated per n (one thread owns one n: no races), in opmath (float for bf16/float, double for
// double). casog/nets.py's shift_bilinear is the reference this kernel is tested against.
//
// With relu, x is a pre-activation and the kernel computes shift(ReLU(x)) in the same pass (ReLU on
// each tap as it is read), and the backward multiplies by ReLU's derivative [x > 0] as it writes:
// the two passes over the map that ReLU and its backward would make on their own are saved.
#include <torch/extension.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

namespace {

inline int64_t clamp_index(int64_t i, int64_t n) { return std::min<int64_t>(std::max<int64_t>(i, 0), n - 1); }

// The columns w whose taps w + k and w + k + 1 both lie inside 0..W−1: [lo, hi). Within a row, those
// outputs read two contiguous streams of the input row (offsets k·C and (k + 1)·C) — one vectorisable
// loop over w·C + c — and only the few border columns take the clamped, scalar path.
inline void interior(int64_t k, int64_t W, int64_t& lo, int64_t& hi) {
  lo = std::min<int64_t>(std::max<int64_t>(-k, 0), W);
  hi = std::max<int64_t>(std::min<int64_t>(W - 1 - k, W), lo);
}

template <typename A>
inline A relu_if(A v, bool relu) { return relu && v < A(0) ? A(0) : v; }  // NaN stays NaN, as torch.relu

template <typename T, bool RELU>
void forward_impl(const T* x, T* out, int64_t N, int64_t H, int64_t W, int64_t C,
                  int64_t kh, double fh_, int64_t kw, double fw_) {
  using acc_t = at::opmath_type<T>;
  auto ld = [](T v) { return relu_if(acc_t(v), RELU); };
  const acc_t fh = static_cast<acc_t>(fh_), fw = static_cast<acc_t>(fw_);
  const int64_t row = W * C;
  int64_t lo, hi;
  interior(kw, W, lo, hi);
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(row, 1));
  at::parallel_for(0, N * H, grain, [&](int64_t begin, int64_t end) {
    for (int64_t nh = begin; nh < end; ++nh) {
      const int64_t n = nh / H, h = nh % H;
      const T* r0 = x + (n * H + clamp_index(h + kh, H)) * row;
      const T* r1 = x + (n * H + clamp_index(h + kh + 1, H)) * row;
      T* o = out + nh * row;
      auto one = [&](int64_t w) {  // a border column: clamped taps
        const int64_t w0 = clamp_index(w + kw, W) * C, w1 = clamp_index(w + kw + 1, W) * C;
        for (int64_t i = 0; i < C; ++i) {
          const acc_t top = ld(r0[w0 + i]) + fw * (ld(r0[w1 + i]) - ld(r0[w0 + i]));
          const acc_t bot = ld(r1[w0 + i]) + fw * (ld(r1[w1 + i]) - ld(r1[w0 + i]));
          o[w * C + i] = static_cast<T>(top + fh * (bot - top));
        }
      };
      for (int64_t w = 0; w < lo; ++w) one(w);
      const T* __restrict__ a = r0 + kw * C;
      const T* __restrict__ b = r0 + (kw + 1) * C;
      const T* __restrict__ c = r1 + kw * C;
      const T* __restrict__ d = r1 + (kw + 1) * C;
      T* __restrict__ oo = o;
      for (int64_t j = lo * C; j < hi * C; ++j) {
        const acc_t top = ld(a[j]) + fw * (ld(b[j]) - ld(a[j]));
        const acc_t bot = ld(c[j]) + fw * (ld(d[j]) - ld(c[j]));
        oo[j] = static_cast<T>(top + fh * (bot - top));
      }
      for (int64_t w = hi; w < W; ++w) one(w);
    }
  });
}

// acc[clamp(w + k)·C + c] += wt · g[w·C + c] over one row: a contiguous stream inside, clamped borders.
template <typename T, typename A>
inline void scatter_row(A* __restrict__ acc, const T* __restrict__ g, A wt, int64_t k, int64_t W, int64_t C) {
  // w + k inside 0..W−1 for w in [lo, hi)
  const int64_t lo = std::min<int64_t>(std::max<int64_t>(-k, 0), W);
  const int64_t hi = std::max<int64_t>(std::min<int64_t>(W - k, W), lo);
  for (int64_t w = 0; w < lo; ++w)
    for (int64_t i = 0; i < C; ++i) acc[i] += wt * A(g[w * C + i]);
  A* __restrict__ dst = acc + k * C;
  for (int64_t j = lo * C; j < hi * C; ++j) dst[j] += wt * A(g[j]);
  for (int64_t w = hi; w < W; ++w)
    for (int64_t i = 0; i < C; ++i) acc[(W - 1) * C + i] += wt * A(g[w * C + i]);
}

// x: the pre-activation when the forward applied ReLU (the gradient is kept where x > 0), else null.
template <typename T>
void backward_impl(const T* g, const T* x, T* gx, int64_t N, int64_t H, int64_t W, int64_t C,
                   int64_t kh, double fh_, int64_t kw, double fw_) {
  using acc_t = at::opmath_type<T>;
  const acc_t fh = static_cast<acc_t>(fh_), fw = static_cast<acc_t>(fw_);
  const acc_t w00 = (1 - fh) * (1 - fw), w01 = (1 - fh) * fw, w10 = fh * (1 - fw), w11 = fh * fw;
  const int64_t row = W * C, plane = H * row;
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(static_cast<size_t>(plane));
    for (int64_t n = begin; n < end; ++n) {
      std::fill(acc.begin(), acc.end(), acc_t(0));
      for (int64_t h = 0; h < H; ++h) {
        acc_t* r0 = acc.data() + clamp_index(h + kh, H) * row;
        acc_t* r1 = acc.data() + clamp_index(h + kh + 1, H) * row;
        const T* gh = g + (n * H + h) * row;
        scatter_row(r0, gh, w00, kw, W, C);
        scatter_row(r0, gh, w01, kw + 1, W, C);
        scatter_row(r1, gh, w10, kw, W, C);
        scatter_row(r1, gh, w11, kw + 1, W, C);
      }
      T* __restrict__ out = gx + n * plane;
      if (x != nullptr) {
        const T* __restrict__ xn = x + n * plane;
        for (int64_t j = 0; j < plane; ++j) out[j] = static_cast<T>(acc_t(xn[j]) > acc_t(0) ? acc[j] : acc_t(0));
      } else {
        for (int64_t j = 0; j < plane; ++j) out[j] = static_cast<T>(acc[j]);
      }
    }
  });
}

void check(const torch::Tensor& x) {
  TORCH_CHECK(x.device().is_cpu(), "alix_shift: a CPU tensor is needed");
  TORCH_CHECK(x.dim() == 4 && x.is_contiguous(), "alix_shift: a contiguous (N, H, W, C) tensor is needed");
}

}  // namespace

torch::Tensor shift_forward(torch::Tensor x, int64_t kh, double fh, int64_t kw, double fw, bool relu) {
  check(x);
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "alix_shift_forward", [&] {
    auto f = relu ? forward_impl<scalar_t, true> : forward_impl<scalar_t, false>;
    f(x.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), x.size(0), x.size(1), x.size(2), x.size(3), kh, fh, kw, fw);
  });
  return out;
}

// pre: the forward's pre-activation when it applied ReLU, else an undefined tensor.
torch::Tensor shift_backward(torch::Tensor g, int64_t kh, double fh, int64_t kw, double fw,
                             c10::optional<torch::Tensor> pre) {
  check(g);
  const bool relu = pre.has_value() && pre->defined();
  if (relu) {
    check(*pre);
    TORCH_CHECK(pre->sizes() == g.sizes() && pre->scalar_type() == g.scalar_type(),
                "alix_shift: the pre-activation must match the gradient's shape and dtype");
  }
  auto gx = torch::empty_like(g);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, g.scalar_type(), "alix_shift_backward", [&] {
    backward_impl<scalar_t>(g.data_ptr<scalar_t>(), relu ? pre->data_ptr<scalar_t>() : nullptr,
                            gx.data_ptr<scalar_t>(), g.size(0), g.size(1), g.size(2), g.size(3), kh, fh, kw, fw);
  });
  return gx;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("shift_forward", &shift_forward, "A-LIX shift (of ReLU(x) with relu), forward (N, H, W, C)");
  m.def("shift_backward", &shift_backward, "A-LIX shift, backward: the adjoint of shift_forward");
}
