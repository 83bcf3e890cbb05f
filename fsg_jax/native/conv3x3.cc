// Direct 3x3 convolutions (stride 1, zero padding 1, NHWC x HWIO, float32) as XLA FFI handlers: the
// forward pass (also the input gradient, with the kernel flipped and its channels swapped) and the kernel
// gradient, where XLA:CPU's own convolutions are slow: at few channels, and the kernel gradient at every
// width (measurements: benchmarks/native_conv.py, benchmarks/results/native_conv.json).
//
// Output channels: 4, or a multiple of 8, processed in groups of up to 32 (V lanes x NV AVX vectors).
// Forward: each task takes whole output rows; a block of PB output pixels x one group is held in
// registers while the 3 x 3 taps and the input channels are summed into it (one broadcast input value
// times one kernel row per tap and channel). Every output is summed in the same order whatever the
// threading: taps row-major, then input channels.
// Kernel gradient: dk[i,j,c,:] = sum over (n, h, w) of x[n,h+i-1,w+j-1,c] * g[n,h,w,:]. The (n, h) rows are
// split into a number of chunks that depends only on the shapes; each chunk sums its rows into its own
// partial kernel (CB input channels x one group in registers per tap while a row is swept), and the
// partials are added in chunk order, so the result does not depend on the thread count either.
//
// Built by `python -m fsg_jax.native` (fsg_jax/native/__init__.py's FLAGS); loaded only where the CPU has
// AVX2 and FMA.
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

template <int V> struct Vec;
template <> struct Vec<8> {
  typedef __m256 T;
  static inline T load(const float* p) { return _mm256_loadu_ps(p); }
  static inline void store(float* p, T v) { _mm256_storeu_ps(p, v); }
  static inline T bcast(const float* p) { return _mm256_broadcast_ss(p); }
  static inline T zero() { return _mm256_setzero_ps(); }
  static inline T fma(T a, T b, T c) { return _mm256_fmadd_ps(a, b, c); }
  static inline T add(T a, T b) { return _mm256_add_ps(a, b); }
};
template <> struct Vec<4> {
  typedef __m128 T;
  static inline T load(const float* p) { return _mm_loadu_ps(p); }
  static inline void store(float* p, T v) { _mm_storeu_ps(p, v); }
  static inline T bcast(const float* p) { return _mm_broadcast_ss(p); }
  static inline T zero() { return _mm_setzero_ps(); }
  static inline T fma(T a, T b, T c) { return _mm_fmadd_ps(a, b, c); }
  static inline T add(T a, T b) { return _mm_add_ps(a, b); }
};

constexpr int64_t kDwChunks = 32;
constexpr int64_t kMinTaskMacs = 1 << 21;

// Runs body(chunk) for chunk in [0, n) on the caller and the intra-op pool; returns when all are done.
template <typename F>
static void parallel_for(ffi::ThreadPool& pool, int64_t n, F body) {
  if (n == 1) return body(0);
  int64_t workers = std::min<int64_t>(std::max<int64_t>(pool.num_threads(), 1), n);
  struct State { std::atomic<int64_t> next{0}; std::atomic<int64_t> done{0}; std::mutex m; std::condition_variable cv; };
  auto st = std::make_shared<State>();
  auto run = [st, n, body]() {
    int64_t k;
    while ((k = st->next.fetch_add(1)) < n) {
      body(k);
      if (st->done.fetch_add(1) + 1 == n) { std::lock_guard<std::mutex> l(st->m); st->cv.notify_all(); }
    }
  };
  for (int64_t t = 1; t < workers; ++t) { auto task = run; pool.Schedule(std::move(task)); }
  run();
  std::unique_lock<std::mutex> l(st->m);
  st->cv.wait(l, [&] { return st->done.load() == n; });
}

// The output channels are processed in groups of up to 32: [co0, co0 + width) for co0 = 0, 32, ..., with
// width 4 (CO == 4), 8, 16, 24 or 32. `for_groups` calls f(co0, V, NV, B) for each, with V lanes x NV vectors
// and B the register block's other side (PB output pixels in the forward pass, CB input channels in the
// kernel gradient) as compile-time constants: the one table of register blocks.
template <int N> using Int = std::integral_constant<int, N>;

template <typename F>
static inline void for_groups(int64_t CO, F f) {
  for (int64_t co0 = 0; co0 < CO; co0 += 32) {
    switch (std::min<int64_t>(32, CO - co0)) {
      case 4: f(co0, Int<4>{}, Int<1>{}, Int<8>{}); break;
      case 8: f(co0, Int<8>{}, Int<1>{}, Int<8>{}); break;
      case 16: f(co0, Int<8>{}, Int<2>{}, Int<6>{}); break;
      case 24: f(co0, Int<8>{}, Int<3>{}, Int<4>{}); break;
      default: f(co0, Int<8>{}, Int<4>{}, Int<3>{}); break;
    }
  }
}

// out[n,h,w,co0:co0+V*NV] = sum_{i,j,c} x[n,h+i-1,w+j-1,c] * k[i,j,c,co0:...] for the PB pixels from w0
// (EDGE: only the pb first ones, skipping taps outside the image).
template <int V, int NV, int PB, bool EDGE>
static inline void fwd_block(const float* __restrict x, const float* __restrict k, float* __restrict out,
                             int64_t H, int64_t W, int64_t C, int64_t CO, int64_t co0, int64_t h, int64_t w0,
                             int pb) {
  typedef Vec<V> O;
  typedef typename O::T T;
  T acc[PB][NV];
#pragma GCC unroll 16
  for (int p = 0; p < PB; ++p)
#pragma GCC unroll 8
    for (int v = 0; v < NV; ++v) acc[p][v] = O::zero();
  for (int i = 0; i < 3; ++i) {
    int64_t ih = h + i - 1;
    if (ih < 0 || ih >= H) continue;
    const float* xr = x + ih * W * C;
    for (int j = 0; j < 3; ++j) {
      const float* kk = k + (i * 3 + j) * C * CO + co0;
      const float* xp = xr + (w0 + j - 1) * C;
      bool ok[PB];
#pragma GCC unroll 16
      for (int p = 0; p < PB; ++p) ok[p] = !EDGE || (p < pb && w0 + p + j - 1 >= 0 && w0 + p + j - 1 < W);
      for (int64_t c = 0; c < C; ++c) {
        T kv[NV];
#pragma GCC unroll 8
        for (int v = 0; v < NV; ++v) kv[v] = O::load(kk + c * CO + v * V);
#pragma GCC unroll 16
        for (int p = 0; p < PB; ++p) {
          if (EDGE && !ok[p]) continue;
          T s = O::bcast(xp + p * C + c);
#pragma GCC unroll 8
          for (int v = 0; v < NV; ++v) acc[p][v] = O::fma(s, kv[v], acc[p][v]);
        }
      }
    }
  }
  float* o = out + (h * W + w0) * CO + co0;
#pragma GCC unroll 16
  for (int p = 0; p < PB; ++p)
    if (!EDGE || p < pb)
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) O::store(o + p * CO + v * V, acc[p][v]);
}

template <int V, int NV, int PB>
static void fwd_group_row(const float* x, const float* k, float* out, int64_t H, int64_t W, int64_t C, int64_t CO,
                          int64_t co0, int64_t h) {
  int64_t w0 = PB;
  fwd_block<V, NV, PB, true>(x, k, out, H, W, C, CO, co0, h, 0, (int)std::min<int64_t>(PB, W));
  for (; w0 + PB < W; w0 += PB) fwd_block<V, NV, PB, false>(x, k, out, H, W, C, CO, co0, h, w0, PB);
  if (w0 < W) fwd_block<V, NV, PB, true>(x, k, out, H, W, C, CO, co0, h, w0, (int)(W - w0));
}

// One output row of image `x` (H, W, C) into `out` (H, W, CO).
static void fwd_row(const float* x, const float* k, float* out, int64_t H, int64_t W, int64_t C, int64_t CO,
                    int64_t h) {
  for_groups(CO, [&](int64_t co0, auto v, auto nv, auto pb) {
    fwd_group_row<decltype(v)::value, decltype(nv)::value, decltype(pb)::value>(x, k, out, H, W, C, CO, co0, h);
  });
}

static void fwd_impl(ffi::ThreadPool& pool, const float* x, const float* k, float* out,
                     int64_t N, int64_t H, int64_t W, int64_t C, int64_t CO) {
  // tasks of whole rows: about 8 per thread (dynamic balance when another thunk shares the threads), but
  // of at least kMinTaskMacs multiply-adds each (small layers do not pay for scheduling). Each output is
  // computed by one task, so the chunking does not change the results.
  int64_t rows = N * H;
  if (rows == 0) return;
  int64_t threads = std::max<int64_t>(pool.num_threads(), 1);
  int64_t rows_per = std::max<int64_t>((rows + 8 * threads - 1) / (8 * threads),
                                       kMinTaskMacs / std::max<int64_t>(1, W * 9 * C * CO) + 1);
  parallel_for(pool, (rows + rows_per - 1) / rows_per, [=](int64_t ch) {
    for (int64_t r = ch * rows_per; r < std::min(rows, (ch + 1) * rows_per); ++r) {
      int64_t n = r / H, h = r % H;
      fwd_row(x + n * H * W * C, k, out + n * H * W * CO, H, W, C, CO, h);
    }
  });
}

// dst[b, co0:co0+V*NV] += sum_{w in [wlo, whi)} xr[w+j-1, c0+b] * gr[w, co0:...] for b < cb (FULL: cb == CB).
template <int V, int NV, int CB, bool FULL>
static inline void dw_tap(const float* __restrict xr, const float* __restrict gr, float* __restrict dst,
                          int64_t C, int64_t CO, int64_t co0, int64_t c0, int cb, int j, int64_t wlo, int64_t whi) {
  typedef Vec<V> O;
  typedef typename O::T T;
  T acc[CB][NV];
#pragma GCC unroll 16
  for (int b = 0; b < CB; ++b)
#pragma GCC unroll 8
    for (int v = 0; v < NV; ++v) acc[b][v] = O::zero();
  for (int64_t w = wlo; w < whi; ++w) {
    const float* xp = xr + (w + j - 1) * C + c0;
    T gv[NV];
#pragma GCC unroll 8
    for (int v = 0; v < NV; ++v) gv[v] = O::load(gr + w * CO + co0 + v * V);
#pragma GCC unroll 16
    for (int b = 0; b < CB; ++b) {
      if (!FULL && b >= cb) break;
      T s = O::bcast(xp + b);
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) acc[b][v] = O::fma(s, gv[v], acc[b][v]);
    }
  }
  float* d = dst + co0;
#pragma GCC unroll 16
  for (int b = 0; b < CB; ++b)
    if (FULL || b < cb)
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) O::store(d + b * CO + v * V, O::add(O::load(d + b * CO + v * V), acc[b][v]));
}

template <int V, int NV, int CB>
static void dw_group(const float* xr, const float* gr, float* dst, int64_t C, int64_t CO, int64_t co0, int j,
                     int64_t wlo, int64_t whi) {
  for (int64_t c0 = 0; c0 < C; c0 += CB) {
    int cb = (int)std::min<int64_t>(CB, C - c0);
    if (cb == CB) dw_tap<V, NV, CB, true>(xr, gr, dst + c0 * CO, C, CO, co0, c0, cb, j, wlo, whi);
    else dw_tap<V, NV, CB, false>(xr, gr, dst + c0 * CO, C, CO, co0, c0, cb, j, wlo, whi);
  }
}

// acc (3, 3, C, CO) += the kernel gradient of the (n, h) rows [r0, r0 + nrows).
static void dw_rows(const float* x, const float* g, float* acc, int64_t H, int64_t W, int64_t C, int64_t CO,
                    int64_t r0, int64_t nrows) {
  for (int64_t r = r0; r < r0 + nrows; ++r) {
    int64_t n = r / H, h = r % H;
    const float* gr = g + r * W * CO;
    for (int i = 0; i < 3; ++i) {
      int64_t ih = h + i - 1;
      if (ih < 0 || ih >= H) continue;
      const float* xr = x + (n * H + ih) * W * C;
      for (int j = 0; j < 3; ++j) {
        int64_t wlo = std::max<int64_t>(0, 1 - j), whi = std::min<int64_t>(W, W + 1 - j);
        float* dst = acc + (i * 3 + j) * C * CO;
        for_groups(CO, [&](int64_t co0, auto v, auto nv, auto cb) {
          dw_group<decltype(v)::value, decltype(nv)::value, decltype(cb)::value>(xr, gr, dst, C, CO, co0, j, wlo,
                                                                                  whi);
        });
      }
    }
  }
}

static void dw_impl(ffi::ThreadPool& pool, const float* x, const float* g, float* dk,
                    int64_t N, int64_t H, int64_t W, int64_t C, int64_t CO) {
  int64_t rows = N * H, size = 9 * C * CO;
  if (rows == 0) { std::fill(dk, dk + size, 0.f); return; }
  // the number of partial sums is a function of the shape only (deterministic sums): up to kDwChunks, each
  // of at least kMinTaskMacs multiply-adds; one chunk sums straight into dk
  int64_t chunks = std::max<int64_t>(1, std::min<int64_t>({rows, kDwChunks, rows * W * size / kMinTaskMacs}));
  if (chunks == 1) {
    std::fill(dk, dk + size, 0.f);
    dw_rows(x, g, dk, H, W, C, CO, 0, rows);
    return;
  }
  std::vector<float> partial(chunks * size, 0.f);
  parallel_for(pool, chunks, [&, size](int64_t ch) {
    int64_t r0 = rows * ch / chunks, r1 = rows * (ch + 1) / chunks;
    dw_rows(x, g, partial.data() + ch * size, H, W, C, CO, r0, r1 - r0);
  });
  for (int64_t e = 0; e < size; ++e) {
    float s = 0.f;
    for (int64_t ch = 0; ch < chunks; ++ch) s += partial[ch * size + e];
    dk[e] = s;
  }
}

static bool supported_channels(int64_t CO) { return CO == 4 || (CO > 0 && CO % 8 == 0); }

static ffi::Error invalid(const char* what) { return ffi::Error(ffi::ErrorCode::kInvalidArgument, what); }

// x (N, H, W, C), k (3, 3, C, CO) -> out (N, H, W, CO).
static ffi::Error Fwd(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k,
                      ffi::ResultBuffer<ffi::F32> out) {
  auto d = x.dimensions(), kd = k.dimensions(), od = out->dimensions();
  if (d.size() != 4 || kd.size() != 4 || od.size() != 4) return invalid("fsg_conv3x3_fwd: rank-4 operands expected");
  int64_t N = d[0], H = d[1], W = d[2], C = d[3], CO = kd[3];
  if (kd[0] != 3 || kd[1] != 3 || kd[2] != C || od[0] != N || od[1] != H || od[2] != W || od[3] != CO)
    return invalid("fsg_conv3x3_fwd: shapes must be x (N,H,W,C), k (3,3,C,CO), out (N,H,W,CO)");
  if (!supported_channels(CO)) return invalid("fsg_conv3x3_fwd: output channels must be 4 or a multiple of 8");
  fwd_impl(pool, x.typed_data(), k.typed_data(), out->typed_data(), N, H, W, C, CO);
  return ffi::Error::Success();
}

// x (N, H, W, C), g (N, H, W, CO) -> dk (3, 3, C, CO).
static ffi::Error Dw(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                     ffi::ResultBuffer<ffi::F32> dk) {
  auto d = x.dimensions(), gd = g.dimensions(), kd = dk->dimensions();
  if (d.size() != 4 || gd.size() != 4 || kd.size() != 4) return invalid("fsg_conv3x3_dw: rank-4 operands expected");
  int64_t N = d[0], H = d[1], W = d[2], C = d[3], CO = gd[3];
  if (gd[0] != N || gd[1] != H || gd[2] != W || kd[0] != 3 || kd[1] != 3 || kd[2] != C || kd[3] != CO)
    return invalid("fsg_conv3x3_dw: shapes must be x (N,H,W,C), g (N,H,W,CO), dk (3,3,C,CO)");
  if (!supported_channels(CO)) return invalid("fsg_conv3x3_dw: output channels must be 4 or a multiple of 8");
  dw_impl(pool, x.typed_data(), g.typed_data(), dk->typed_data(), N, H, W, C, CO);
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(FsgConv3x3Fwd, Fwd,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(FsgConv3x3Dw, Dw,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
