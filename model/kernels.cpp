// The training step's per-group operations as CPU loops that read each row once or twice: a
// stage's grouping (gather, geometric affine, concatenation), a residual block's first BatchNorm +
// ReLU, and attention pooling over a group's neighbours. model/kernels.py builds this file at first
// use, wraps grouping and pooling in autograd functions and says why; model/residual_block.py uses
// the BatchNorm loops. tests/test_kernels.py and tests/test_residual_block.py hold them, and their
// gradients, to the plain forms in float64.
//
// A group (K neighbours of one centroid, C <= 512 channels) fits in the first-level cache, so each
// loop keeps its rows there: where torch writes and reads back a tensor of the whole batch per step
// (offsets, the normalised offsets, the concatenation; the scores, the weighted rows, two gradients
// and their sum; BatchNorm's output, its ReLU's and their gradients), these write only their
// outputs. Sums over many rows accumulate in double.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <initializer_list>
#include <tuple>
#include <type_traits>
#include <utility>
#include <vector>

namespace {

using at::Tensor;

void check(const Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu() && t.is_contiguous() && t.dim() == dim, name,
              ": must be a contiguous CPU tensor of ", dim, " dimensions, got ", t.sizes());
}

// a per-channel parameter of n numbers, in the dtype of the rows it applies to
void check_vector(const Tensor& t, const char* name, int64_t n, const Tensor& rows) {
  TORCH_CHECK(t.is_contiguous() && t.numel() == n && t.scalar_type() == rows.scalar_type(), name,
              ": must hold ", n, " contiguous numbers of ", rows.scalar_type(), ", got ", t.sizes(), " of ",
              t.scalar_type());
}

// Partial sums over [0, n) in a fixed number of chunks, so that the result does not depend on the
// number of threads: fn(begin, end, partial) adds its rows' sums to partial[0, width).
template <typename F>
std::vector<double> chunked_sum(int64_t n, int64_t width, F fn) {
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(n, 64));
  std::vector<double> partial(chunks * width, 0.0), total(width, 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) fn(c * n / chunks, (c + 1) * n / chunks, &partial[c * width]);
  });
  for (int64_t c = 0; c < chunks; ++c)
    for (int64_t j = 0; j < width; ++j) total[j] += partial[c * width + j];
  return total;
}

// f(width) with the network's channel counts as compile-time constants (3 and 6 for the points and
// their grouping, 8 to 256 for the layers), 0 for any other: with the width known, the loops over
// a row have fixed lengths, vectorise whole and keep a row's sums in registers. Without it they
// ran at a quarter of memory speed on 8 to 32 channels, the loop's own cost per row dominating.
template <typename F>
void with_width(int64_t n, F f) {
  switch (n) {
    case 3: return f(std::integral_constant<int64_t, 3>{});
    case 6: return f(std::integral_constant<int64_t, 6>{});
    case 8: return f(std::integral_constant<int64_t, 8>{});
    case 16: return f(std::integral_constant<int64_t, 16>{});
    case 32: return f(std::integral_constant<int64_t, 32>{});
    case 64: return f(std::integral_constant<int64_t, 64>{});
    case 128: return f(std::integral_constant<int64_t, 128>{});
    case 256: return f(std::integral_constant<int64_t, 256>{});
    default: return f(std::integral_constant<int64_t, 0>{});
  }
}

// n numbers of scratch for a loop at width N (with_width): on the stack where N > 0, so that they
// may live in registers, else on the heap
template <typename T, int64_t N>
struct Scratch {
  T fixed[N > 0 ? N : 1];
  std::vector<T> heap;
  explicit Scratch(int64_t n) : heap(N > 0 ? 0 : n) {}
  T* data() { return N > 0 ? fixed : heap.data(); }
};

constexpr int64_t kBlock = 64;  // rows whose sums add up in the rows' precision before double

// Per-column sums over M rows in fixed chunks (chunked_sum), each block of kBlock rows summed in T
// first: row(i, part) adds row i's `width` values to part (NS = width where it is a constant).
template <typename T, int64_t NS, typename Row>
std::vector<double> row_sums(int64_t M, int64_t width, Row row) {
  return chunked_sum(M, width, [&](int64_t i0, int64_t i1, double* acc) {
    Scratch<T, NS> scratch(width);
    T* part = scratch.data();
    for (int64_t b0 = i0; b0 < i1; b0 += kBlock) {
      std::fill(part, part + width, T(0));
      for (int64_t i = b0; i < std::min(i1, b0 + kBlock); ++i) row(i, part);
      for (int64_t j = 0; j < width; ++j) acc[j] += double(part[j]);
    }
  });
}

// ---- grouping: x[b, s, k] = (alpha * (f[n_k] - f[c_s]) / (std_b + eps) + beta, f[c_s]) ----------

// W: C where with_width made it a constant, else 0
template <typename T, int64_t W>
struct Groups {
  const T* f;          // [B, N, C] features of the previous stage's points
  const int64_t* nbr;  // [B, S, K] neighbour indices into N
  const int64_t* ctr;  // [B, S] centroid indices into N
  int64_t B, N, C, S, K;
  int64_t width() const { return W > 0 ? W : C; }
  const T* row(int64_t b, int64_t i) const { return f + (b * N + i) * width(); }
  const T* neighbour(int64_t b, int64_t s, int64_t k) const { return row(b, nbr[(b * S + s) * K + k]); }
  const T* centre(int64_t b, int64_t s) const { return row(b, ctr[b * S + s]); }
};

void check_groups(const Tensor& feats, const Tensor& nbr, const Tensor& ctr) {
  check(feats, "feats", 3);
  check(nbr, "neighbours", 3);
  check(ctr, "centres", 2);
  TORCH_CHECK(nbr.scalar_type() == at::kLong && ctr.scalar_type() == at::kLong,
              "neighbours, centres: must be int64");
  TORCH_CHECK(nbr.size(0) == feats.size(0) && ctr.size(0) == feats.size(0) && ctr.size(1) == nbr.size(1),
              "neighbours [B, S, K] and centres [B, S] must match feats [B, N, C]");
}

template <typename T, int64_t W>
Groups<T, W> groups(const Tensor& feats, const Tensor& nbr, const Tensor& ctr) {
  check_groups(feats, nbr, ctr);
  return {feats.data_ptr<T>(), nbr.data_ptr<int64_t>(), ctr.data_ptr<int64_t>(), feats.size(0),
          feats.size(1), feats.size(2), nbr.size(1), nbr.size(2)};
}

// -> x [B, S, K, 2C], stats [B, 2]: each sample's mean and unbiased std of its offsets
std::vector<Tensor> group_affine_forward(const Tensor& feats, const Tensor& nbr, const Tensor& ctr,
                                         const Tensor& alpha, const Tensor& beta, double eps) {
  check_groups(feats, nbr, ctr);
  for (const Tensor* idx : {&nbr, &ctr})  // the loops read feats' rows at these, here and backward
    TORCH_CHECK(idx->numel() == 0 || (idx->min().item<int64_t>() >= 0 && idx->max().item<int64_t>() < feats.size(1)),
                "neighbours, centres: must index feats' ", feats.size(1), " points");
  check_vector(alpha, "alpha", feats.size(2), feats);
  check_vector(beta, "beta", feats.size(2), feats);
  Tensor x = at::empty({feats.size(0), nbr.size(1), nbr.size(2), 2 * feats.size(2)}, feats.options());
  Tensor stats = at::empty({feats.size(0), 2}, feats.options());
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "group_affine_forward", [&] {
    using T = scalar_t;
    const T* a = alpha.data_ptr<T>();
    const T* be = beta.data_ptr<T>();
    T* out = x.data_ptr<T>();
    T* st = stats.data_ptr<T>();
    with_width(feats.size(2), [&](auto width) {
    constexpr int64_t N = decltype(width)::value;
    const auto g = groups<T, N>(feats, nbr, ctr);
    const int64_t B = g.B, S = g.S, K = g.K, C = g.width();
    const double n = double(S * K * C);
    std::vector<double> scale(B);
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      constexpr int64_t NS = 2 * N;  // a group's sums per channel, in its own precision
      Scratch<T, NS> scratch(2 * C);
      T* gs = scratch.data();
      T* gq = gs + C;
      for (int64_t b = b0; b < b1; ++b) {
        double sum = 0, squares = 0;  // the offsets' sum and sum of squares
        for (int64_t s = 0; s < S; ++s) {
          const T* c = g.centre(b, s);
          _Pragma("omp simd") for (int64_t j = 0; j < 2 * C; ++j) gs[j] = 0;
          for (int64_t k = 0; k < K; ++k) {
            const T* p = g.neighbour(b, s, k);
            _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) {
              const T o = p[j] - c[j];
              gs[j] += o;
              gq[j] += o * o;
            }
          }
          for (int64_t j = 0; j < C; ++j) {
            sum += double(gs[j]);
            squares += double(gq[j]);
          }
        }
        const double std = std::sqrt(std::max(0.0, (squares - sum * sum / n) / (n - 1)));
        st[2 * b] = T(sum / n);
        st[2 * b + 1] = T(std);
        scale[b] = 1.0 / (std + eps);
      }
    });
    at::parallel_for(0, B * S, 16, [&](int64_t i0, int64_t i1) {
      constexpr int64_t NS = N;
      Scratch<T, NS> scratch(C);
      T* w = scratch.data();
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t b = i / S, s = i % S;
        for (int64_t j = 0; j < C; ++j) w[j] = T(a[j] * scale[b]);  // alpha / (std + eps)
        const T* c = g.centre(b, s);
        for (int64_t k = 0; k < K; ++k) {
          const T* p = g.neighbour(b, s, k);
          T* o = out + ((i * K) + k) * 2 * C;
          _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) o[j] = (p[j] - c[j]) * w[j] + be[j];
          _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) o[C + j] = c[j];
        }
      }
    });
    });
  });
  return {x, stats};
}

// dx [B, S, K, 2C] -> dfeats [B, N, C], dalpha [C], dbeta [C]
std::vector<Tensor> group_affine_backward(const Tensor& dx, const Tensor& feats, const Tensor& nbr,
                                          const Tensor& ctr, const Tensor& alpha, const Tensor& stats,
                                          double eps) {
  check(dx, "grad", 4);
  check_vector(alpha, "alpha", feats.size(2), feats);
  check_vector(stats, "stats", 2 * feats.size(0), feats);
  TORCH_CHECK(dx.size(0) == feats.size(0) && dx.size(1) == nbr.size(1) && dx.size(2) == nbr.size(2) &&
                  dx.size(3) == 2 * feats.size(2),
              "grad: must be [B, S, K, 2C], got ", dx.sizes());
  Tensor dfeats = at::zeros_like(feats);
  Tensor dalpha = at::empty_like(alpha), dbeta = at::empty_like(alpha);
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "group_affine_backward", [&] {
    using T = scalar_t;
    const int64_t B = feats.size(0), channels = feats.size(2);
    const T* a = alpha.data_ptr<T>();
    const T* st = stats.data_ptr<T>();
    const T* d = dx.data_ptr<T>();
    T* df = dfeats.data_ptr<T>();
    // per sample and channel: r = sum(dx_norm * offset), q = sum(dx_norm), where dx_norm is the
    // gradient at the normalised offsets (dx's first C channels)
    std::vector<double> r(B * channels, 0.0), q(B * channels, 0.0), coef(B);
    with_width(channels, [&](auto width) {
    constexpr int64_t N = decltype(width)::value;
    const auto g = groups<T, N>(feats, nbr, ctr);
    const int64_t S = g.S, K = g.K, C = g.width();
    const double n = double(S * K * C);
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      constexpr int64_t NS = 2 * N;  // a group's sums per channel, in its own precision
      Scratch<T, NS> scratch(2 * C);
      T* gr = scratch.data();
      T* gq = gr + C;
      for (int64_t b = b0; b < b1; ++b) {
        double* rb = &r[b * C];
        double* qb = &q[b * C];
        for (int64_t s = 0; s < S; ++s) {
          const T* c = g.centre(b, s);
          _Pragma("omp simd") for (int64_t j = 0; j < 2 * C; ++j) gr[j] = 0;
          for (int64_t k = 0; k < K; ++k) {
            const T* p = g.neighbour(b, s, k);
            const T* dk = d + (((b * S + s) * K) + k) * 2 * C;
            _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) {
              gr[j] += dk[j] * (p[j] - c[j]);
              gq[j] += dk[j];
            }
          }
          for (int64_t j = 0; j < C; ++j) {
            rb[j] += double(gr[j]);
            qb[j] += double(gq[j]);
          }
        }
        // d std = -sum(alpha r) / (std + eps)^2; std's gradient at an offset o is (o - mean) / ((n - 1) std)
        const double std = double(st[2 * b + 1]), scale = 1.0 / (std + eps);
        double dstd = 0;
        for (int64_t j = 0; j < C; ++j) dstd -= double(a[j]) * rb[j] * scale * scale;
        coef[b] = std > 0 ? dstd / ((n - 1) * std) : 0.0;
      }
    });
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      constexpr int64_t NS = 2 * N;  // alpha / (std + eps), and the centroid's gradient
      Scratch<T, NS> scratch(2 * C);
      T* w = scratch.data();
      T* dc = w + C;
      for (int64_t b = b0; b < b1; ++b) {
        const double scale = 1.0 / (double(st[2 * b + 1]) + eps);
        for (int64_t j = 0; j < C; ++j) w[j] = T(a[j] * scale);
        const T mean = st[2 * b], k1 = T(coef[b]);
        T* dfb = df + b * g.N * C;
        for (int64_t s = 0; s < S; ++s) {
          const T* c = g.centre(b, s);
          _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) dc[j] = 0;
          for (int64_t k = 0; k < K; ++k) {
            const int64_t i = g.nbr[(b * S + s) * K + k];
            const T* p = g.row(b, i);
            const T* dk = d + (((b * S + s) * K) + k) * 2 * C;
            T* dp = dfb + i * C;
            _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) {
              const T doff = dk[j] * w[j] + k1 * (p[j] - c[j] - mean);
              dp[j] += doff;
              dc[j] += dk[C + j] - doff;
            }
          }
          T* dcs = dfb + g.ctr[b * S + s] * C;
          _Pragma("omp simd") for (int64_t j = 0; j < C; ++j) dcs[j] += dc[j];
        }
      }
    });
    });
    const int64_t C = channels;
    T* da = dalpha.data_ptr<T>();
    T* db = dbeta.data_ptr<T>();
    for (int64_t j = 0; j < C; ++j) {
      double sa = 0, sb = 0;
      for (int64_t b = 0; b < B; ++b) {
        sa += r[b * C + j] / (double(st[2 * b + 1]) + eps);
        sb += q[b * C + j];
      }
      da[j] = T(sa);
      db[j] = T(sb);
    }
  });
  return {dfeats, dalpha, dbeta};
}

// ---- BatchNorm + ReLU after a Linear: h = relu(scale y + shift), y [M, H] ----------------------
// (model/residual_block.py: the statistics, their exchange between processes and the algebra)

// y [M, H] -> [2, H] float64: each channel's sum and sum of squares
Tensor bn_moments(const Tensor& y) {
  check(y, "y", 2);
  const int64_t M = y.size(0), H = y.size(1);
  Tensor out = at::empty({2, H}, y.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(y.scalar_type(), "bn_moments", [&] {
    using T = scalar_t;
    const T* ys = y.data_ptr<T>();
    with_width(H, [&](auto width) {
      constexpr int64_t N = decltype(width)::value;
      const int64_t W = N > 0 ? N : H;
      constexpr int64_t NS = 2 * N;  // each channel's sum and sum of squares
      const auto sums = row_sums<T, NS>(M, 2 * W, [&](int64_t i, T* part) {
        _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) {
          const T v = ys[i * W + j];
          part[j] += v;
          part[W + j] += v * v;
        }
      });
      std::copy(sums.begin(), sums.end(), out.data_ptr<double>());
    });
  });
  return out;
}

// grad [M, C], out [M, C] or undefined -> dz [M, C], sums [C] float64: dz = grad where out > 0 and 0
// elsewhere (the gradient through a ReLU whose output is `out`), or grad itself; sums = its column
// sums (folded_bn's sum(x) and sum(dz), where torch's column sum ran at a tenth of memory speed)
std::vector<Tensor> relu_grad_sums(const Tensor& grad, const c10::optional<Tensor>& out_opt) {
  check(grad, "grad", 2);
  const Tensor out = out_opt.has_value() ? *out_opt : Tensor();
  if (out.defined()) {
    check(out, "out", 2);
    TORCH_CHECK(out.sizes() == grad.sizes() && out.scalar_type() == grad.scalar_type(),
                "out: must be grad's shape ", grad.sizes(), " and dtype, got ", out.sizes());
  }
  const int64_t M = grad.size(0), H = grad.size(1);
  Tensor dz = out.defined() ? at::empty_like(grad) : grad;
  Tensor total = at::empty({H}, grad.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "relu_grad_sums", [&] {
    using T = scalar_t;
    const T* gs = grad.data_ptr<T>();
    const T* os = out.defined() ? out.data_ptr<T>() : nullptr;
    T* ds = dz.data_ptr<T>();
    with_width(H, [&](auto width) {
      constexpr int64_t N = decltype(width)::value;
      const int64_t W = N > 0 ? N : H;
      const auto sums = row_sums<T, N>(M, W, [&](int64_t i, T* part) {
        if (os == nullptr) {
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) part[j] += gs[i * W + j];
        } else {
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) {
            const T g = gs[i * W + j];  // read unconditionally: a load under the condition
            const T v = os[i * W + j] > T(0) ? g : T(0);  // vectorises as a masked load, 10x slower
            ds[i * W + j] = v;
            part[j] += v;
          }
        }
      });
      std::copy(sums.begin(), sums.end(), total.data_ptr<double>());
    });
  });
  return {dz, total};
}

// y [M, H] and the per-channel parameters of the BatchNorm loops
void check_bn(const Tensor& y, const Tensor& grad, std::initializer_list<std::pair<const char*, const Tensor*>> params) {
  check(y, "y", 2);
  if (grad.defined()) {
    check(grad, "grad", 2);
    TORCH_CHECK(grad.sizes() == y.sizes(), "grad: must be the shape of y, ", y.sizes(), ", got ", grad.sizes());
  }
  for (const auto& [name, t] : params) check_vector(*t, name, y.size(1), y);
}

// -> h = relu(scale y + shift) [M, H], and its column sums [H] in float64 (the next layer's fold
// needs them: model/folded_bn.py)
std::vector<Tensor> bn_relu(const Tensor& y, const Tensor& scale, const Tensor& shift) {
  check_bn(y, Tensor(), {{"scale", &scale}, {"shift", &shift}});
  const int64_t M = y.size(0), H = y.size(1);
  Tensor h = at::empty_like(y);
  Tensor total = at::empty({H}, y.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(y.scalar_type(), "bn_relu", [&] {
    using T = scalar_t;
    const T* ys = y.data_ptr<T>();
    const T* a = scale.data_ptr<T>();
    const T* c = shift.data_ptr<T>();
    T* hs = h.data_ptr<T>();
    with_width(H, [&](auto width) {
      constexpr int64_t N = decltype(width)::value;
      const int64_t W = N > 0 ? N : H;
      const auto sums = row_sums<T, N>(M, W, [&](int64_t i, T* part) {
        _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) {
          const T v = std::max(ys[i * W + j] * a[j] + c[j], T(0));
          hs[i * W + j] = v;
          part[j] += v;
        }
      });
      std::copy(sums.begin(), sums.end(), total.data_ptr<double>());
    });
  });
  return {h, total};
}

// dz = dh where a y + c > 0 (ReLU's mask, from its input), 0 elsewhere
template <typename T>
inline T relu_grad(T y, T dh, T a, T c) {
  return y * a + c > T(0) ? dh : T(0);
}

// dh [M, H] the gradient at h -> [2, H] float64: sum(dz) and sum(dz (y - mean)), with dz = dh where
// h > 0 (the pre-activation, recomputed from y) and 0 elsewhere
Tensor bn_relu_grad_moments(const Tensor& dh, const Tensor& y, const Tensor& scale, const Tensor& shift,
                            const Tensor& mean) {
  check_bn(y, dh, {{"scale", &scale}, {"shift", &shift}, {"mean", &mean}});
  const int64_t M = y.size(0), H = y.size(1);
  Tensor out = at::empty({2, H}, y.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(y.scalar_type(), "bn_relu_grad_moments", [&] {
    using T = scalar_t;
    const T* ys = y.data_ptr<T>();
    const T* ds = dh.data_ptr<T>();
    const T* a = scale.data_ptr<T>();
    const T* c = shift.data_ptr<T>();
    const T* mu = mean.data_ptr<T>();
    with_width(H, [&](auto width) {
      constexpr int64_t N = decltype(width)::value;
      const int64_t W = N > 0 ? N : H;
      constexpr int64_t NS = 2 * N;
      const auto sums = row_sums<T, NS>(M, 2 * W, [&](int64_t i, T* part) {
        _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) {
          const T yv = ys[i * W + j], dz = relu_grad(yv, ds[i * W + j], a[j], c[j]);
          part[j] += dz;
          part[W + j] += dz * (yv - mu[j]);
        }
      });
      std::copy(sums.begin(), sums.end(), out.data_ptr<double>());
    });
  });
  return out;
}

// -> dy = scale dz + k (y - mean) + b [M, H]: BatchNorm's input gradient with the whole batch's sums
// folded into k and b per channel
Tensor bn_relu_backward(const Tensor& dh, const Tensor& y, const Tensor& scale, const Tensor& shift,
                        const Tensor& mean, const Tensor& k, const Tensor& b) {
  check_bn(y, dh, {{"scale", &scale}, {"shift", &shift}, {"mean", &mean}, {"k", &k}, {"b", &b}});
  const int64_t M = y.size(0), H = y.size(1);
  Tensor dy = at::empty_like(y);
  AT_DISPATCH_FLOATING_TYPES(y.scalar_type(), "bn_relu_backward", [&] {
    using T = scalar_t;
    const T* ys = y.data_ptr<T>();
    const T* ds = dh.data_ptr<T>();
    const T* a = scale.data_ptr<T>();
    const T* c = shift.data_ptr<T>();
    const T* mu = mean.data_ptr<T>();
    const T* ks = k.data_ptr<T>();
    const T* bs = b.data_ptr<T>();
    T* out = dy.data_ptr<T>();
    with_width(H, [&](auto width) {
      constexpr int64_t N = decltype(width)::value;
      const int64_t W = N > 0 ? N : H;
      at::parallel_for(0, M, 2048, [&](int64_t i0, int64_t i1) {
        for (int64_t i = i0; i < i1; ++i)
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) {
            const T yv = ys[i * W + j];
            out[i * W + j] = a[j] * relu_grad(yv, ds[i * W + j], a[j], c[j]) + ks[j] * (yv - mu[j]) + bs[j];
          }
      });
    });
  });
  return dy;
}

// ---- attention pooling: weights = softmax_L(v w + b), pooled = sum_L weights v -------------------
// with v = x, or v = relu(x) where `relu`: then the block before the pooling need not write its
// activated output, nor its backward pass over it for the ReLU's mask

template <bool RELU, typename T>
inline T value(T v) {
  return RELU ? std::max(v, T(0)) : v;
}

// 8 floats or 4 doubles (gcc ignores the vector attribute on a dependent type: one typedef each)
template <typename T>
struct VecOf;
template <>
struct VecOf<float> {
  typedef float type __attribute__((vector_size(32)));
};
template <>
struct VecOf<double> {
  typedef double type __attribute__((vector_size(32)));
};

// relu?(x) . w over n numbers, n = N where N > 0. In explicit vectors where N is whole vectors: the
// compiler, given a fixed-length loop, vectorised across a group's rows instead, with gathers.
template <bool RELU, int64_t N, typename T>
inline T dot(const T* x, const T* w, int64_t n) {
  using V = typename VecOf<T>::type;
  constexpr int64_t L = sizeof(V) / sizeof(T);
  if constexpr (N > 0 && N % L == 0) {
    V acc = {};
    for (int64_t k = 0; k < N; k += L) {
      V xv, wv;
      std::memcpy(&xv, x + k, sizeof xv);
      std::memcpy(&wv, w + k, sizeof wv);
      if constexpr (RELU) xv = xv > T(0) ? xv : V{};
      acc += xv * wv;
    }
    T total = 0;
    for (int64_t l = 0; l < L; ++l) total += acc[l];
    return total;
  } else {
    T total = 0;
    _Pragma("omp simd reduction(+ : total)")
    for (int64_t j = 0; j < n; ++j) total += value<RELU>(x[j]) * w[j];
    return total;
  }
}

// f.template operator()<RELU>() with the flag as a constant, so that each loop vectorises
template <typename F>
void with_relu(bool relu, F f) {
  if (relu) f(std::true_type{});
  else f(std::false_type{});
}

// x [G, L, D] -> pooled [G, D], weights [G, L]
std::vector<Tensor> attention_pool_forward(const Tensor& x, const Tensor& w, const Tensor& bias, bool relu) {
  check(x, "x", 3);
  const int64_t G = x.size(0), L = x.size(1), D = x.size(2);
  check_vector(w, "weight", D, x);
  check_vector(bias, "bias", 1, x);
  Tensor pooled = at::empty({G, D}, x.options()), weights = at::empty({G, L}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "attention_pool_forward", [&] {
    using T = scalar_t;
    const T* xs = x.data_ptr<T>();
    const T* ws = w.data_ptr<T>();
    const T b = bias.data_ptr<T>()[0];
    T* ps = pooled.data_ptr<T>();
    T* as = weights.data_ptr<T>();
    with_relu(relu, [&](auto flag) {
    with_width(D, [&](auto width) {
    constexpr bool RELU = decltype(flag)::value;
    constexpr int64_t N = decltype(width)::value;
    const int64_t W = N > 0 ? N : D;
    at::parallel_for(0, G, 64, [&](int64_t g0, int64_t g1) {
      constexpr int64_t NS = N;
      Scratch<T, NS> scratch(W);
      T* sum = scratch.data();
      for (int64_t g = g0; g < g1; ++g) {
        const T* xg = xs + g * L * W;
        T* ag = as + g * L;
        T top = -INFINITY;
        for (int64_t l = 0; l < L; ++l) {
          const T score = b + dot<RELU, N>(xg + l * W, ws, W);
          ag[l] = score;
          top = std::max(top, score);
        }
        T total = 0;
        for (int64_t l = 0; l < L; ++l) total += (ag[l] = std::exp(ag[l] - top));
        // the weighted sum in `sum` (registers for a fixed width), not in the output: a sum in memory
        // waits on its own store every row
        _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) sum[j] = 0;
        for (int64_t l = 0; l < L; ++l) {
          const T al = (ag[l] /= total);
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) sum[j] += al * value<RELU>(xg[l * W + j]);
        }
        std::copy(sum, sum + W, ps + g * W);
      }
    });
    });
    });
  });
  return {pooled, weights};
}

// -> dx [G, L, D], dw [D], db [1], from the gradients at pooled [G, D] and at weights [G, L]
std::vector<Tensor> attention_pool_backward(const Tensor& dpooled, const Tensor& dweights, const Tensor& x,
                                            const Tensor& w, const Tensor& weights, const Tensor& pooled,
                                            bool relu) {
  check(x, "x", 3);
  const int64_t G = x.size(0), L = x.size(1), D = x.size(2);
  check_vector(w, "weight", D, x);
  for (const auto& [name, t, rows, width] :
       {std::tuple{"grad", &dpooled, G, D}, {"pooled", &pooled, G, D}, {"grad of the weights", &dweights, G, L},
        {"weights", &weights, G, L}}) {
    check(*t, name, 2);
    TORCH_CHECK(t->size(0) == rows && t->size(1) == width, name, ": must be [", rows, ", ", width, "], got ",
                t->sizes());
  }
  Tensor dx = at::empty_like(x), dw = at::empty_like(w), db = at::empty({1}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "attention_pool_backward", [&] {
    using T = scalar_t;
    const T* xs = x.data_ptr<T>();
    const T* ws = w.data_ptr<T>();
    const T* as = weights.data_ptr<T>();
    const T* ps = pooled.data_ptr<T>();
    const T* dps = dpooled.data_ptr<T>();
    const T* das = dweights.data_ptr<T>();
    T* dxs = dx.data_ptr<T>();
    // the score's gradient q = a (v . dp - pooled . dp + da - sum(a da)) gives dw = sum(q v), db = sum(q)
    std::vector<double> sums;
    with_relu(relu, [&](auto flag) {
    with_width(D, [&](auto width) {
    constexpr bool RELU = decltype(flag)::value;
    constexpr int64_t N = decltype(width)::value;
    const int64_t W = N > 0 ? N : D;
    sums = chunked_sum(G, W + 1, [&](int64_t g0, int64_t g1, double* acc) {
      std::vector<T> q(L);
      // a group's sum(q v), and a row's gradient before the mask: on the stack for a fixed width
      constexpr int64_t NS = 2 * N;
      Scratch<T, NS> scratch(2 * W);
      T* part = scratch.data();
      T* grad = part + W;
      for (int64_t g = g0; g < g1; ++g) {
        const T* xg = xs + g * L * W;
        const T* ag = as + g * L;
        const T* dpg = dps + g * W;
        const T* dag = das + g * L;
        T base = 0;
        _Pragma("omp simd reduction(+ : base)")
        for (int64_t j = 0; j < W; ++j) base += ps[g * W + j] * dpg[j];
        for (int64_t l = 0; l < L; ++l) base += ag[l] * dag[l];
        T qsum = 0;
        for (int64_t l = 0; l < L; ++l) {
          q[l] = ag[l] * (dag[l] + dot<RELU, N>(xg + l * W, dpg, W) - base);
          qsum += q[l];
        }
        acc[W] += double(qsum);
        _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) part[j] = 0;
        for (int64_t l = 0; l < L; ++l) {
          const T al = ag[l], ql = q[l];
          const T* xl = xg + l * W;
          T* dxl = dxs + (g * L + l) * W;
          // the mask in a loop of its own: fused with the products, gcc 12's loop ran 9x slower
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) grad[j] = al * dpg[j] + ql * ws[j];
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) dxl[j] = !RELU || xl[j] > T(0) ? grad[j] : T(0);
          _Pragma("omp simd") for (int64_t j = 0; j < W; ++j) part[j] += ql * value<RELU>(xl[j]);
        }
        for (int64_t j = 0; j < W; ++j) acc[j] += double(part[j]);
      }
    });
    });
    });
    T* dws = dw.data_ptr<T>();
    for (int64_t j = 0; j < D; ++j) dws[j] = T(sums[j]);
    db.data_ptr<T>()[0] = T(sums[D]);
  });
  return {dx, dw, db};
}

}  // namespace

TORCH_LIBRARY(pepnet, m) {
  m.def("group_affine_forward(Tensor feats, Tensor neighbours, Tensor centres, Tensor alpha, Tensor beta, float eps) -> Tensor[]");
  m.def("group_affine_backward(Tensor grad, Tensor feats, Tensor neighbours, Tensor centres, Tensor alpha, Tensor stats, float eps) -> Tensor[]");
  m.def("bn_moments(Tensor y) -> Tensor");
  m.def("relu_grad_sums(Tensor grad, Tensor? out) -> Tensor[]");
  m.def("bn_relu(Tensor y, Tensor scale, Tensor shift) -> Tensor[]");
  m.def("bn_relu_grad_moments(Tensor grad, Tensor y, Tensor scale, Tensor shift, Tensor mean) -> Tensor");
  m.def("bn_relu_backward(Tensor grad, Tensor y, Tensor scale, Tensor shift, Tensor mean, Tensor k, Tensor b) -> Tensor");
  m.def("attention_pool_forward(Tensor x, Tensor weight, Tensor bias, bool relu) -> Tensor[]");
  m.def("attention_pool_backward(Tensor grad, Tensor grad_weights, Tensor x, Tensor weight, Tensor weights, Tensor pooled, bool relu) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(pepnet, CPU, m) {
  m.impl("group_affine_forward", group_affine_forward);
  m.impl("group_affine_backward", group_affine_backward);
  m.impl("bn_moments", bn_moments);
  m.impl("relu_grad_sums", relu_grad_sums);
  m.impl("bn_relu", bn_relu);
  m.impl("bn_relu_grad_moments", bn_relu_grad_moments);
  m.impl("bn_relu_backward", bn_relu_backward);
  m.impl("attention_pool_forward", attention_pool_forward);
  m.impl("attention_pool_backward", attention_pool_backward);
}
